"""What every lane of a tick shares, whichever schedule plays it and however it travels.

A tick carries L **lanes** (independent copies of the task stepped together: L = 1 in a
plain run, the replicas of ``[world] replicas``, the starts an evaluation pass plays at
once).  Here, once for every L (only a loop over the lanes tells one lane from many):

* :class:`TickViews`, what one agent is shown at a tick, entry r of each tuple lane r:
  :class:`LaneViews` in one process, :class:`bus.ticks.Obs` over the bus, read by name;
* :func:`nil_lanes`, the lanes whose agents answer None (idle, or the episode ended there);
* :class:`Lanes`, the per-lane state a schedule keeps and shows (:meth:`Lanes.views`,
  :meth:`Lanes.expected_nil`), one world per lane, stepped one lane at a time;
* :class:`Schedule`, all a driver needs of a schedule (the world server's
  ``world.server.ticks.TickDriver``, ``deploy.local.play``): training's
  :class:`world.episodes.Lockstep` and the evaluation's
  :class:`world.evaluation.EvaluationLoop` are both one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple, Protocol

from world.base import Observation, StepResult, World


class TickViews(Protocol):
    """One agent's tick, lane r at entry r of each tuple.  ``episode[r]`` is None where lane
    r is idle (its observation is ()); in an evaluation it is the index of the lane's start
    in the start set, and ``method`` names the pass (None in training)."""

    @property
    def tick(self) -> int: ...
    @property
    def episode(self) -> tuple[int | None, ...]: ...
    @property
    def step(self) -> tuple[int, ...]: ...
    @property
    def observation(self) -> tuple[Observation, ...]: ...
    @property
    def reward(self) -> tuple[float, ...]: ...
    @property
    def terminated(self) -> tuple[bool, ...]: ...
    @property
    def truncated(self) -> tuple[bool, ...]: ...
    @property
    def method(self) -> str | None: ...


class LaneViews(NamedTuple):
    """:class:`TickViews` as a schedule builds them (:meth:`Lanes.views`)."""

    tick: int
    episode: tuple[int | None, ...]
    step: tuple[int, ...]
    observation: tuple[Observation, ...]
    reward: tuple[float, ...]
    terminated: tuple[bool, ...]
    truncated: tuple[bool, ...]
    method: str | None = None


class Schedule(Protocol):
    """What a driver advances tick by tick: ``views()`` for every agent, each answering
    one action per lane (None exactly where ``expected_nil()``), then ``advance(actions)``
    (``actions[agent][lane]``, with what the approximator did for the agents this tick),
    which returns what ended at the tick (episode summaries, evaluation episodes)."""

    tick: int
    finished: bool
    lanes: int

    def views(self) -> Sequence[TickViews]: ...
    def expected_nil(self) -> tuple[bool, ...]: ...
    def advance(
        self,
        actions: Sequence[Sequence[int | None]],
        answered: int = 0,
        failures: Mapping[str, int] | None = None,
    ) -> list: ...


def _nil(episode: int | None, terminated: bool, truncated: bool) -> bool:
    return episode is None or terminated or truncated


def nil_lanes(
    episode: Sequence[int | None], terminated: Sequence[bool], truncated: Sequence[bool]
) -> tuple[bool, ...]:
    """Per lane: its agents answer None this tick (the lane is idle, or its episode ended
    here)."""
    return tuple(map(_nil, episode, terminated, truncated))


_new = tuple.__new__


class Lanes:
    """The lanes of a schedule, one world each: per lane the episode it plays (None: idle),
    its step, every agent's observation and reward for the step into it, and whether the
    episode ended there.  A schedule starts (:meth:`_begin`), steps (:meth:`_step_lane`) and
    idles (:meth:`_idle`) one lane at a time; :meth:`views` shows every lane at once.

    What changes only when an episode begins or ends (the lanes' episodes, where they ended,
    :func:`nil_lanes`) is kept as tuples between those ticks: a tick only reads them."""

    method: str | None = None  # the evaluation's pass
    _over = "the run is finished"  # what views() of a finished schedule says

    def __init__(self, envs: Sequence[World], start_tick: int = 0) -> None:
        self.envs = list(envs)
        self.lanes = n = len(self.envs)
        self.n_agents = self.envs[0].n_agents
        self.tick = start_tick
        self.finished = False
        self._unseen: tuple[Observation, ...] = ((),) * self.n_agents  # an idle lane's
        self._unrewarded = (0.0,) * self.n_agents
        self._episode: list[int | None] = [None] * n
        self._step = [0] * n
        self._obs = [self._unseen] * n  # per lane, every agent's observation
        self._rewards = [self._unrewarded] * n  # per lane, every agent's reward
        self._terminated = [False] * n
        self._truncated = [False] * n
        self._ends: tuple[tuple, ...] | None = None  # (episode, terminated, truncated, nil)

    def _episode_ends(self) -> tuple[tuple, ...]:
        """(episode, terminated, truncated, nil) of every lane, as tuples."""
        ends = self._ends
        if ends is None:
            e, t, u = tuple(self._episode), tuple(self._terminated), tuple(self._truncated)
            ends = self._ends = (e, t, u, nil_lanes(e, t, u))
        return ends

    def views(self) -> list[LaneViews]:
        """What each agent observes at the current tick, in every lane (entry i: agent i)."""
        if self.finished:
            raise RuntimeError(self._over)
        tick, method, step = self.tick, self.method, tuple(self._step)
        episode, term, trunc, _ = self._ends or self._episode_ends()
        # per lane -> per agent: zip(*) (every lane holds n_agents of each; zip's strict=
        # costs a keyword parse a call, every tick); tuple.__new__ skips the named tuple's
        # argument parsing; a loop, not a list comprehension (on CPython 3.11 that builds a
        # function object and a frame a call)
        views = []
        append = views.append
        for o, r in zip(zip(*self._obs), zip(*self._rewards)):  # noqa: B905
            append(_new(LaneViews, (tick, episode, step, o, r, term, trunc, method)))
        return views

    def expected_nil(self) -> tuple[bool, ...]:
        """Per lane: agents answer None there this tick (idle, or its episode ended)."""
        return (self._ends or self._episode_ends())[3]

    def _begin(self, r: int, episode: int | None, observations: tuple[Observation, ...]) -> None:
        """Lane r plays ``episode`` from its world's fresh ``observations`` (None: nothing)."""
        self._episode[r] = episode
        self._step[r] = 0
        self._obs[r] = observations
        self._rewards[r] = self._unrewarded
        self._terminated[r] = self._truncated[r] = False
        self._ends = None

    def _idle(self, r: int) -> None:
        """Lane r plays nothing until it begins again."""
        self._begin(r, None, self._unseen)

    def _step_lane(self, r: int, joint: Sequence[int]) -> StepResult:
        """Step lane r's world with every agent's action there; what it shows next."""
        env = self.envs[r]
        res = env.step(joint)
        self._step[r] = env.steps
        self._obs[r] = res.observations
        self._rewards[r] = res.rewards
        if res.terminated or res.truncated:
            self._terminated[r], self._truncated[r] = res.terminated, res.truncated
            self._ends = None
        return res
