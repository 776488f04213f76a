"""The world interface: what the lockstep loop, the world server, the in-process trainer, the
evaluation, the PettingZoo modules and viewers need from a world, and nothing more.

A world is a simultaneous-move environment of ``n_agents`` robots with ``n_actions``
discrete actions each.  Observations are vectors of small integers:

* each agent's **observation** (an element of :attr:`World.observation_space`) is what its
  learner sees; :class:`world.spaces.MultiDiscrete` turns it into a tabular state;
* the **joint observation** (an element of :attr:`World.state_space`) is the whole team's
  state as the paper writes it (section 4.1's s = [x1, y1, g1, x2, y2, g2], eq. 25's
  16-value S_t); viewers and PettingZoo's ``state()`` show it.  Where every agent observes
  the joint state (the grid, the arena by default) the two coincide.

Beside the rules, a world describes itself for people: :meth:`World.scene` (static: walls,
obstacles, regions, sizes) and :meth:`World.frame` (dynamic: poses, grasps, sensor
readings), both plain maps of numbers, strings and lists that msgpack and JSON carry as
they are; and it names its sets of evaluation starts (:meth:`World.evaluation_starts`).

Worlds are deterministic: the same construction seed, starts and actions give the same
observations bit for bit, in any process.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar, NamedTuple

from world.spaces import MultiDiscrete

Observation = tuple[int, ...]
# Where every robot starts: one pose per agent, in the world's own units (grid: cells (x, y);
# arena: (x, y) in millimetres and optionally a heading in degrees).
Start = tuple[tuple[float, ...], ...]


class StepResult(NamedTuple):
    """The outcome of one joint action."""

    observation: Observation  # the joint observation after the step
    rewards: tuple[float, ...]  # each agent's reward for the step
    terminated: bool  # a terminal state: delivery, or a world-specific failure (no bootstrap)
    truncated: bool  # the step limit ended the episode (bootstrap)
    observations: tuple[Observation, ...]  # what each agent observes after the step


# How an episode ended (World.outcome); worlds may add their own terminal outcomes.
DELIVERED, STEP_LIMIT = "delivered", "step-limit"


class World(ABC):
    """Base class of every world (see the module docstring)."""

    kind: ClassVar[str]  # "grid", "arena": the spec's [world] kind
    n_agents: int
    n_actions: int
    action_names: tuple[str, ...]
    max_steps: int  # episodes are truncated after this many steps
    observation_space: MultiDiscrete  # one agent's observation
    state_space: MultiDiscrete  # the joint observation

    @abstractmethod
    def reset(self, start: Start | None = None, *, episode: int | None = None) -> Observation:
        """Start an episode from ``start`` (None: the world's own choice, which may be drawn
        from its seeded generator); return the joint observation.  Each agent's observation
        is then :meth:`observations`.

        ``episode``: the number of the training episode this starts.  A world with
        randomness (random starts, sensor noise) then draws the episode from (its seed,
        ``episode``) alone, so that a run resumed at a checkpoint replays it exactly;
        without it the world's generator simply continues."""

    @abstractmethod
    def observations(self) -> tuple[Observation, ...]:
        """What each agent observes now (after :meth:`reset`; :meth:`step` returns them)."""

    @abstractmethod
    def step(self, actions: Sequence[int]) -> StepResult:
        """Apply one joint action (one int in ``[0, n_actions)`` per agent)."""

    # -- the episode's bookkeeping: a world sets these three in __init__ and keeps them up to
    # date; the three properties below read them
    _t: int  # steps taken in the current episode
    _done: bool  # no episode running (True before the first reset and after its end)
    _outcome: str | None  # how the current episode ended; None while it runs

    def _check_step(self, actions: Sequence[int]) -> None:
        """What every world's :meth:`step` refuses: a finished episode, a joint action of the
        wrong length, an action that is not an int in ``[0, n_actions)``."""
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        n, k = self.n_agents, self.n_actions
        if len(actions) != n:
            raise ValueError(f"expected {n} actions, got {len(actions)}")
        for a in actions:
            if a.__class__ is not int or not 0 <= a < k:
                raise ValueError(f"action {a!r} is not an int in 0..{k - 1}")

    @property
    def steps(self) -> int:
        """Steps taken in the current episode."""
        return self._t

    @property
    def done(self) -> bool:
        """Whether the current episode has ended (True before the first :meth:`reset`)."""
        return self._done

    @property
    def outcome(self) -> str | None:
        """How the current episode ended: ``"delivered"``, ``"step-limit"``, or a
        world-specific terminal outcome (the arena's ``"collision"``); None while it runs."""
        return self._outcome

    @abstractmethod
    def frame(self) -> dict[str, Any]:
        """The dynamic state for viewers: a map of plain values (msgpack- and JSON-able)."""

    @abstractmethod
    def scene(self) -> dict[str, Any]:
        """The static description for viewers: a map of plain values; ``scene()["kind"]``
        is :attr:`kind`."""

    @abstractmethod
    def evaluation_starts(self) -> dict[str, tuple[Start, ...]]:
        """Named sets of starts to evaluate a policy from, in a fixed order.  The first start
        of the first set is the world's reference start (the report's greedy check)."""

    # -- optional ---------------------------------------------------------------------------
    def seed(self, seed: int | None) -> None:  # noqa: B027 (a no-op default, not abstract)
        """Reseed the world's own generator (random starts, sensor noise); worlds without
        randomness ignore it."""

    def evaluation_overrides(self, name: str) -> dict[str, Any]:
        """``[world]`` settings the evaluation set ``name`` is played with (e.g. the arena's
        ``*-noisy`` sets: sensor noise); none by default."""
        return {}

    def potentials(self) -> tuple[float, ...] | None:
        """Each agent's shaping potential Phi in the current state (:mod:`world.shaping`),
        if the world defines one; None otherwise (no shaping possible)."""
        return None

    def optimal_steps(self, start: Start | None = None) -> int | None:
        """The exact minimum number of steps to complete the task from ``start``, if the
        world can compute it (the grid's solver); None otherwise."""
        return None

    def render_path(self, path: Sequence[Observation]) -> str | None:
        """A text picture of an episode's joint observations, if the world has one: a
        caption line (the legend), then the picture."""
        return None

    def reference_start(self) -> Start:
        """The first start of the first set of :meth:`evaluation_starts`."""
        return next(iter(self.evaluation_starts().values()))[0]
