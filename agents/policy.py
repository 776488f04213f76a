"""What a robot does with a tick: its *policy*, the one thing (with the world's schedule)
that tells training from evaluation.

A tick shows each robot its :class:`world.lanes.TickViews` (every lane's observation: the
schedule's own views in one process, the ``obs`` over the bus); :func:`lane_states` turns
them into tabular states (the only check of the observations on the robot's side), the
policy answers one action per lane, and :meth:`after` does what can wait until the answer
is on its way.

* :class:`Learning`: training, the modified WoLF-PHC of eqs. 10-15 in every lane
  (:meth:`agents.robot.Robot.decide`), learning after the answer (:meth:`Robot.learn`).
* :class:`Greedy`: evaluation, the greedy joint policy of eq. 26 learning nothing; where the
  table does not know a state (:meth:`Robot.knows`) the pass's approximator answers
  (one batch a tick for the distinct states of every lane, in lane order); a failed batch
  falls back to the table for its lanes and is counted by reason.

The agent process and the in-process driver (``deploy.local.play``) call exactly these.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType

from agents.robot import Robot
from bus.errors import AskFailed
from world.base import Observation
from world.lanes import TickViews, nil_lanes

Ask = Callable[[Sequence[Observation]], Sequence[int]]
"""Asks the approximator: this robot's action for each observation (one batch, in order),
or raises :class:`AskFailed`."""

Decision = tuple[list[int | None], int, Mapping[str, int]]
"""One action per lane (None: idle or ended), lanes the approximator answered, failed lanes
by reason."""
_NO_FAILURES: Mapping[str, int] = MappingProxyType({})


def lane_states(robot: Robot, views: TickViews) -> list[int | None]:
    """The tabular state of every lane (None where idle); ValueError, before anything is
    decided, if an observation lies outside the robot's observation space."""
    index = robot.space.index
    observation = views.observation
    states: list[int | None] = []
    append = states.append
    r = 0  # no zip/map: building the iterator costs more than a lane
    for e in views.episode:
        append(None if e is None else index(observation[r]))
        r += 1  # noqa: SIM113 (enumerate builds an iterator a tick)
    return states


class Learning:
    """Training: WoLF-PHC in every lane (eqs. 10-15)."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.after = robot.learn  # the updates decide left for after the answer

    def decide(self, views: TickViews, states: Sequence[int | None]) -> Decision:
        actions = self.robot.decide(states, views.reward, views.terminated, views.truncated)
        return actions, 0, _NO_FAILURES


class LoopEscape:
    """Not eq. 26: a robot that counts how often it has seen its observation in this episode
    takes, on the k-th time, the greedy action plus k - 1 (modulo the actions), so a greedy
    loop in visited rows is left (``wolfpack eval --escape``)."""

    def __init__(self, n_actions: int) -> None:
        self.n_actions = n_actions
        self.seen: Counter = Counter()

    def reset(self) -> None:
        self.seen = Counter()

    def __call__(self, observation: Observation, action: int) -> int:
        self.seen[observation] += 1
        return (action + self.seen[observation] - 1) % self.n_actions


class Greedy:
    """Evaluation: eq. 26 in every lane, the pass's approximator (``asks[views.method]``,
    None or absent: the table alone) where the table does not know the state; ``escape``:
    :class:`LoopEscape` per lane."""

    def __init__(
        self, robot: Robot, *, escape: bool = False, asks: Mapping[str, Ask | None] | None = None
    ) -> None:
        self.robot = robot
        self.escape = escape
        self.asks = dict(asks or {})
        self._escapes: dict[int, LoopEscape] = {}  # per lane

    def decide(self, views: TickViews, states: Sequence[int | None]) -> Decision:
        robot = self.robot
        learner = robot.learner
        nil = nil_lanes(views.episode, views.terminated, views.truncated)
        observation = views.observation
        ask = self.asks.get(views.method) if views.method is not None else None
        need: dict[Observation, None] = {}  # states to ask for, in lane order
        if ask is not None:
            for r, s in enumerate(states):
                if not nil[r] and not robot.knows(s):
                    need[observation[r]] = None
        answers: dict[Observation, int] = {}
        failures: dict[str, int] = {}
        if need:
            asked = list(need)
            try:
                got = ask(asked)
                if len(got) != len(asked):
                    raise AskFailed("malformed", f"{len(got)} answers for {len(asked)} states")
                answers = dict(zip(asked, map(int, got), strict=True))
            except AskFailed as exc:
                failed = sum(1 for r in range(len(nil)) if not nil[r] and observation[r] in need)
                failures[exc.reason] = failed
        actions: list[int | None] = [None] * len(nil)
        answered = 0
        for r, s in enumerate(states):
            if nil[r]:
                continue
            o = observation[r]
            a = answers.get(o)
            if a is None:
                a = learner.greedy_action(s)
            else:
                answered += 1
            if self.escape:
                esc = self._escapes.get(r)
                if esc is None or views.step[r] == 0:
                    esc = self._escapes[r] = LoopEscape(learner.n_actions)
                a = esc(o, a)
            actions[r] = a
        return actions, answered, failures

    def after(self) -> None:
        pass
