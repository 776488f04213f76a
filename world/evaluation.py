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

It is a *schedule* like :class:`world.episodes.Lockstep` (the same ``tick``, ``finished``,
``lanes``, ``views``, ``expected_nil`` and ``advance``) and knows nothing of agents: each
tick every agent is shown a :class:`world.episodes.LaneViews` (``episode``: the index of the
lane's start; ``method``: the pass) and answers one action per lane (None where the lane is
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
from world.episodes import LaneViews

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


class EvaluationLoop:
    """Every start of ``starts`` played once per method of ``methods`` in ``len(envs)``
    lanes, one tick at a time (see the module docstring)."""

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
        self.envs = list(envs)
        self.lanes = len(self.envs)
        self.n_agents = self.envs[0].n_agents
        self.starts = list(starts)
        self.methods = list(methods)
        self.keep_frames = frames
        self.tick = start_tick
        self.finished = False
        self.results: dict[str, list[EvalEpisode | None]] = {}
        self.answered: dict[str, int] = {}  # per method: agent-steps the approximator answered
        self.failures: dict[str, Counter] = {}  # per method: failed queries by reason
        n = self.lanes
        self._start: list[int | None] = [None] * n
        self._path: list[list[Observation]] = [[] for _ in range(n)]
        self._frames: list[list[dict]] = [[] for _ in range(n)]
        self._obs: list[tuple[Observation, ...]] = [()] * n
        self._rewards: list[tuple[float, ...]] = [(0.0,) * self.n_agents] * n
        self._terminated = [False] * n
        self._truncated = [False] * n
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

    def _begin_episode(self, lane: int, start: int | None) -> None:
        self._terminated[lane] = self._truncated[lane] = False
        self._rewards[lane] = (0.0,) * self.n_agents
        if start is None or start >= len(self.starts):
            self._start[lane] = None
            self._obs[lane] = ()
            return
        env = self.envs[lane]
        joint = env.reset(self.starts[start], episode=EPISODE_BASE + start)
        self._start[lane] = start
        self._obs[lane] = env.observations()
        self._path[lane] = [joint]
        self._frames[lane] = [env.frame()] if self.keep_frames else []

    # -- ticks -------------------------------------------------------------------------------
    def views(self) -> list[LaneViews]:
        """What each agent observes at the current tick, in every lane."""
        if self.finished:
            raise RuntimeError("the evaluation is over")
        start = tuple(self._start)
        step = tuple(0 if s is None else e.steps for s, e in zip(start, self.envs, strict=True))
        term, trunc = tuple(self._terminated), tuple(self._truncated)
        method = self.methods[self._pass]
        return [
            LaneViews(
                self.tick,
                start,
                step,
                tuple(() if s is None else o[i] for s, o in zip(start, self._obs, strict=True)),
                tuple(r[i] for r in self._rewards),
                term,
                trunc,
                method,
            )
            for i in range(self.n_agents)
        ]

    def expected_nil(self) -> tuple[bool, ...]:
        """Per lane: agents answer None there this tick (idle, or its episode ended)."""
        return tuple(
            s is None or t or u
            for s, t, u in zip(self._start, self._terminated, self._truncated, strict=True)
        )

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
            raise RuntimeError("the evaluation is over")
        method = self.methods[self._pass]
        self.answered[method] += answered
        if failures:
            self.failures[method].update(failures)
        self.tick += 1
        ended = []
        results = self.results[method]
        for r in range(self.lanes):
            start = self._start[r]
            if start is None:
                continue
            env = self.envs[r]
            if self._terminated[r] or self._truncated[r]:
                outcome = env.outcome
                ep = EvalEpisode(start, env.steps, outcome == DELIVERED, outcome,
                                 tuple(self._path[r]), tuple(self._frames[r]))  # fmt: skip
                results[start] = ep
                ended.append(ep)
                self._begin_episode(r, start + self.lanes)
                continue
            res = env.step([a[r] for a in actions])  # type: ignore[misc]
            self._obs[r] = res.observations
            self._rewards[r] = res.rewards
            self._path[r].append(res.observation)
            if self.keep_frames:
                self._frames[r].append(env.frame())
            self._terminated[r] = res.terminated
            self._truncated[r] = res.truncated
        if all(s is None for s in self._start):
            self._next_pass()
        return ended

    def episodes(self, method: str) -> list[EvalEpisode]:
        """The episodes of a finished pass, in the order of the starts."""
        eps = self.results.get(method)
        if eps is None or any(e is None for e in eps):
            raise RuntimeError(f"the {method} pass is not finished")
        return eps  # type: ignore[return-value]
