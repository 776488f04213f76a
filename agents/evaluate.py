"""Greedy evaluation of a team of robots (the joint policy of eq. 26), in any world: one
episode at a time (:func:`greedy_rollout`), or one robot in the many lanes of the evaluation
phase (:class:`GreedyLanes`)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from agents.robot import Robot
from bus.errors import ReasonError
from world.base import DELIVERED, Observation, Start, World


@dataclass(frozen=True)
class Rollout:
    delivered: bool
    steps: int
    observations: tuple[tuple[int, ...], ...]  # the joint path, first observation included
    outcome: str | None = None  # world.base.World.outcome at the end
    frames: tuple[dict, ...] = ()  # with frames=True: World.frame() after reset and each step


def greedy_rollout(
    env: World,
    robots: Sequence[Robot],
    start: Start | None = None,
    *,
    frames: bool = False,
) -> Rollout:
    """Run one episode with every robot acting greedily on its own observation, from
    ``start`` (None: the world's reference start); ``env.max_steps`` bounds it.  With
    ``frames`` the world's frames are kept too (where the arena's robots went)."""
    joint = env.reset(env.reference_start() if start is None else start)
    obs = env.observations()
    path = [joint]
    seen = [env.frame()] if frames else []
    while True:
        res = env.step([r.greedy_action(o) for r, o in zip(robots, obs, strict=True)])
        obs = res.observations
        path.append(res.observation)
        if frames:
            seen.append(env.frame())
        if res.terminated or res.truncated:
            outcome = env.outcome
            return Rollout(outcome == DELIVERED, env.steps, tuple(path), outcome, tuple(seen))


# -- the evaluation phase: one robot in every lane of a tick -------------------------------------
class AskFailed(ReasonError):
    """The approximator did not answer (``reason``: timeout, or its error reply's reason)."""

    def __init__(self, reason: str, message: str = "") -> None:
        super().__init__(message or reason)
        self.reason = reason


Ask = Callable[[Sequence[Observation]], Sequence[int]]
"""Asks the approximator: this robot's action for each observation (one batch, in order),
or raises :class:`AskFailed`."""


class GreedyLanes:
    """One robot in the evaluation phase (``world.evaluation``): in every lane of a tick it
    takes its greedy action (eq. 26, :meth:`Robot.greedy_action`'s rule) and learns nothing;
    where its table does not know the state (:meth:`Robot.knows`) and the pass has an
    approximator (``ask``), that answers instead, one batch a tick for the distinct states
    of all lanes, in lane order.  A failed batch falls back to the table for its lanes and is
    counted by reason.  ``escape``: the loop escape of ``deploy.evaluation`` (each lane
    counts the observations it has seen in its episode)."""

    def __init__(self, robot: Robot, n_actions: int, *, escape: bool = False) -> None:
        self.robot = robot
        self.n_actions = n_actions
        self.escape = escape
        self._seen: dict[int, Counter] = {}  # per lane, this episode's observations

    def decide(
        self,
        step: Sequence[int],
        observation: Sequence[Observation],
        nil: Sequence[bool],
        ask: Ask | None,
    ) -> tuple[list[int | None], int, dict[str, int]]:
        """Actions for one tick (None where ``nil``: an idle lane or an ended episode), the
        number of lanes the approximator answered, and failed lanes by reason."""
        robot, learner = self.robot, self.robot.learner
        index = robot.space.index
        lanes = len(observation)
        states: list[int | None] = [None] * lanes
        need: dict[Observation, None] = {}  # states to ask for, in lane order
        for r in range(lanes):
            if nil[r]:
                continue
            o = observation[r]
            s = states[r] = index(o)
            if ask is not None and not robot.knows(s):
                need[o] = None
        answers: dict[Observation, int] = {}
        failures: dict[str, int] = {}
        if need:
            asked = list(need)
            try:
                got = ask(asked)  # type: ignore[misc]
                if len(got) != len(asked):
                    raise AskFailed("malformed", f"{len(got)} answers for {len(asked)} states")
                answers = dict(zip(asked, map(int, got), strict=True))
            except AskFailed as exc:
                failed = sum(1 for r in range(lanes) if not nil[r] and observation[r] in need)
                failures[exc.reason] = failed
        actions: list[int | None] = [None] * lanes
        answered = 0
        for r in range(lanes):
            s = states[r]
            if s is None:
                continue
            o = observation[r]
            a = answers.get(o)
            if a is None:
                a = learner.greedy_action(s)
            else:
                answered += 1
            if self.escape:
                seen = self._seen.get(r)
                if seen is None or step[r] == 0:
                    seen = self._seen[r] = Counter()
                seen[o] += 1
                a = (a + seen[o] - 1) % self.n_actions
            actions[r] = a
        return actions, answered, failures
