"""The evaluation phase's lockstep: the trained team acting from every start of a set, one
pass per method, many starts at once.

After training, the paper tests the learned joint policy (eq. 26) "from a random initial
position on the bottom line" (section 4.1), first with the Q-tables alone, then with the
approximators answering the states the tables never visited.  Here every start of a named
set (``World.evaluation_starts``) is played once per method, and the methods are played one
after another as **passes**.  Within a pass the starts are spread over ``len(envs)``
**lanes**, independent copies of the world stepped in the same tick: lane r plays starts r,
r + L, r + 2L, ... one after the other, so a pass of n starts takes about n / L episodes'
worth of ticks.  Greedy episodes learn nothing and each starts from its own start, so the
results do not depend on the number of lanes or on the order the starts are played in.

It is a *schedule* (:class:`world.lanes.Schedule`) like :class:`world.episodes.Lockstep`,
with the same lanes (:class:`world.lanes.Lanes`), and knows nothing of agents: each tick
every agent is shown a :class:`world.lanes.LaneViews` (``episode``: the index of the lane's
start; ``method``: the pass) and answers one action per lane (None where the lane is
idle or its episode ended at that tick).  A pass begins as soon as the one before it ends,
at the next tick.  The in-process evaluation (``deploy.local.play``) and the world server's
tick driver drive the same loop.

Each evaluation episode is reset with ``episode = EPISODE_BASE + its start's index``, so a
world with randomness (the arena's sensor noise) draws the same noise for a start in every
pass and whatever lane plays it.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from world.base import DELIVERED, Observation, Start, World
from world.lanes import Lanes

EPISODE_BASE = 1 << 32
"""Evaluation episodes are numbered from here (``World.reset(episode=...)``), apart from
training's."""


@dataclass(frozen=True)
class EvaluationPlan:
    """What an evaluation plays: every start of the set ``starts_name`` once per method,
    ``lanes`` of them at a time; how robots ask the approximator (``ask``, ``timeout``) and
    whether they use the loop escape (``escape``, not eq. 26); ``world``: ``[world]``
    settings the lanes' worlds play with instead of the run's (``World.evaluation_overrides``:
    the arena's ``*-noisy`` sets add sensor noise), as (key, value) pairs."""

    starts_name: str
    starts: tuple[Start, ...]
    methods: tuple[str, ...]
    lanes: int
    ask: str = "unvisited"
    escape: bool = False
    timeout: float = 0.1
    world: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if not self.starts:
            raise ValueError(f"the start set {self.starts_name!r} is empty")
        if not self.methods or len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods must be distinct and at least one: {self.methods}")
        if not 1 <= self.lanes <= len(self.starts):
            raise ValueError(f"lanes must be 1..{len(self.starts)} (the starts), not {self.lanes}")

    def announcement(self) -> dict:
        """What ``world/info`` says of the evaluation to come."""
        return {
            "starts": self.starts_name,
            "n_starts": len(self.starts),
            "methods": list(self.methods),
            "lanes": self.lanes,
        }


@dataclass(frozen=True)
class EvalEpisode:
    """One start played greedily to its end."""

    start: int  # index in the start set
    steps: int
    delivered: bool
    outcome: str | None
    path: tuple[Observation, ...]  # the joint observations, the first included
    frames: tuple[dict, ...] = ()  # World.frame() after the reset and each step, if kept


class EvaluationLoop(Lanes):
    """Every start of ``starts`` played once per method of ``methods`` in ``len(envs)``
    lanes, one tick at a time (see the module docstring)."""

    _over = "the evaluation is over"

    def __init__(
        self,
        envs: Sequence[World],
        starts: Sequence[Start],
        methods: Sequence[str],
        *,
        frames: bool = False,
        start_tick: int = 0,
    ) -> None:
        if not envs or len(envs) > len(starts):
            raise ValueError(f"1..{len(starts)} lanes for {len(starts)} starts, not {len(envs)}")
        if not methods:
            raise ValueError("an evaluation needs at least one method")
        super().__init__(envs, start_tick)
        self.starts = list(starts)
        self.methods = list(methods)
        self.keep_frames = frames
        self.results: dict[str, list[EvalEpisode | None]] = {}
        self.answered: dict[str, int] = {}  # per method: agent-steps the approximator answered
        self.failures: dict[str, Counter] = {}  # per method: failed queries by reason
        self._path: list[list[Observation]] = [[] for _ in range(self.lanes)]
        self._frames: list[list[dict]] = [[] for _ in range(self.lanes)]
        self._pass = -1
        self._next_pass()

    # -- passes ------------------------------------------------------------------------------
    @property
    def method(self) -> str | None:
        """The method of the pass in play (None once the evaluation is over)."""
        return None if self.finished else self.methods[self._pass]

    def _next_pass(self) -> None:
        self._pass += 1
        if self._pass == len(self.methods):
            self.finished = True
            return
        method = self.methods[self._pass]
        self.results[method] = [None] * len(self.starts)
        self.answered[method] = 0
        self.failures[method] = Counter()
        for r in range(self.lanes):
            self._begin_episode(r, r)

    def _begin_episode(self, lane: int, start: int) -> None:
        """Lane ``lane`` plays start ``start`` next (is idle once the pass has none left)."""
        if start >= len(self.starts):
            self._idle(lane)
            return
        env = self.envs[lane]
        joint = env.reset(self.starts[start], episode=EPISODE_BASE + start)
        self._begin(lane, start, env.observations())
        self._path[lane] = [joint]
        self._frames[lane] = [env.frame()] if self.keep_frames else []

    def advance(
        self,
        actions: Sequence[Sequence[int | None]],
        answered: int = 0,
        failures: Mapping[str, int] | None = None,
    ) -> list[EvalEpisode]:
        """Apply this tick's actions (``actions[agent][lane]``) and what the approximator
        did for the agents this tick (``answered`` lane-steps, ``failures`` by reason);
        returns the episodes that ended at this tick.  When the last lane of a pass is
        done the next pass begins (or the evaluation is finished)."""
        if self.finished:
            raise RuntimeError(self._over)
        method = self.methods[self._pass]
        self.answered[method] += answered
        if failures:
            self.failures[method].update(failures)
        self.tick += 1
        ended = []
        results = self.results[method]
        for r, joint in enumerate(zip(*actions)):  # noqa: B905 (lane r: every agent's action)
            start = self._episode[r]
            if start is None:
                continue
            env = self.envs[r]
            if self._terminated[r] or self._truncated[r]:  # its episode ended at the last tick
                outcome = env.outcome
                ep = EvalEpisode(start, env.steps, outcome == DELIVERED, outcome,
                                 tuple(self._path[r]), tuple(self._frames[r]))  # fmt: skip
                results[start] = ep
                ended.append(ep)
                self._begin_episode(r, start + self.lanes)
                continue
            res = self._step_lane(r, joint)
            self._path[r].append(res.observation)
            if self.keep_frames:
                self._frames[r].append(env.frame())
        if self._episode.count(None) == self.lanes:  # the pass is done
            self._next_pass()
        return ended

    def episodes(self, method: str) -> list[EvalEpisode]:
        """The episodes of a finished pass, in the order of the starts."""
        eps = self.results.get(method)
        if eps is None or any(e is None for e in eps):
            raise RuntimeError(f"the {method} pass is not finished")
        return eps  # type: ignore[return-value]
