"""Drive a world through a run of episodes one lockstep tick at a time, in L lanes.

The in-process trainer and the world server share this loop, so a run is the same function
of (spec, seed) wherever its agents live.  Every tick carries L **lanes**, independent
copies of the task stepped together (L = 1 for a plain run, the replicas of
``[world] replicas``).  At every tick each agent gets one :class:`LaneViews` (in every lane:
its own observation, its own reward for the step into it, and whether the episode ended
there) and answers one action per lane, None on the tick that ends a lane's episode and
where a lane is idle.  Then :meth:`Lockstep.advance` steps every lane, or starts its next
episode.  Any :class:`world.base.World` can be driven; episodes start where the world
chooses (``reset(episode=n)``).

The evaluation phase (:class:`world.evaluation.EvaluationLoop`) is the same kind of loop
with another *schedule* (which start a lane plays next, no learning): both offer ``tick``,
``finished``, ``lanes``, :meth:`views`, :meth:`expected_nil` and :meth:`advance`, which is
all a driver needs (the world server's tick driver, ``deploy.local.play``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from operator import itemgetter
from typing import NamedTuple

from world.base import DELIVERED, Observation, World
from world.shaping import PotentialShaping


class LaneViews(NamedTuple):
    """What one agent observes at a tick: entry r of each tuple is lane r.  ``episode[r]``
    is None where lane r is idle this tick (its observation is ()); in an evaluation it is
    the index of the lane's start in the start set, and ``method`` names the pass (None in
    training)."""

    tick: int
    episode: tuple[int | None, ...]
    step: tuple[int, ...]
    observation: tuple[Observation, ...]
    reward: tuple[float, ...]
    terminated: tuple[bool, ...]
    truncated: tuple[bool, ...]
    method: str | None = None


_new = tuple.__new__
_first = itemgetter(0)


@dataclass(frozen=True)
class EpisodeSummary:
    episode: int
    steps: int
    returns: tuple[float, ...]
    delivered: bool
    outcome: str | None  # world.base.World.outcome: delivered, step-limit, collision, ...
    replica: int | None = None  # replicated runs (more than one lane): the lane that played it
    # with reward shaping (world.shaping): what the learners were given; ``returns`` stays
    # the task's own (unshaped) rewards
    shaped_returns: tuple[float, ...] | None = None

    def to_dict(self) -> dict:
        d = {
            "episode": self.episode,
            "steps": self.steps,
            "returns": list(self.returns),
            "delivered": self.delivered,
            "outcome": self.outcome,
        }
        if self.replica is not None:
            d["replica"] = self.replica
        if self.shaped_returns is not None:
            d["shaped_returns"] = list(self.shaped_returns)
        return d


class Lockstep:
    """``episodes`` episodes of the task played in ``len(envs)`` lanes at once.

    Every lane runs its own episodes: when one ends (the tick that ends it is answered with
    None), the lane starts the run's next episode at the next tick.  Episodes are numbered
    in the order they start (lane order within a tick), so lane r's first episode is r; each
    is reset with its own number, so a world whose episodes depend on ``(seed, episode)``
    gives every lane different starts.  Episodes finish in the order they end (lane order
    within a tick); :meth:`advance` returns their summaries in that order.  With one lane
    this is the plain sequence of episodes 0, 1, 2, ...

    ``drain_every`` (the checkpoint interval, in episodes): episodes are started in blocks of
    that many; a lane that ends an episode of a block while others still play theirs waits
    until the whole block is done, so that a checkpoint (taken when ``done`` reaches a
    multiple of ``drain_every``) falls between episodes everywhere and is all the run's
    state: (episodes done, next tick).

    ``shaping`` (:class:`world.shaping.PotentialShaping`, ours, not the paper's): the agents
    are shown ``r + scale * (gamma * Phi(s') - Phi(s))`` (Phi of a terminal state 0, Phi from
    :meth:`world.base.World.potentials`) instead of the world's rewards; the summaries keep
    both returns (``returns`` the world's, ``shaped_returns`` the agents').  The world itself
    is untouched, so evaluations play the unshaped task.

    ``start_episode``/``start_tick``: resume at a checkpoint (a world's episode is a function
    of its seed and the episode number, see :meth:`world.base.World.reset`, so nothing else
    of the world needs restoring).
    """

    def __init__(
        self,
        envs: World | Sequence[World],
        episodes: int,
        *,
        drain_every: int = 0,
        start_episode: int = 0,
        start_tick: int = 0,
        shaping: PotentialShaping | None = None,
    ) -> None:
        envs = [envs] if isinstance(envs, World) else list(envs)
        if not envs:
            raise ValueError("a run needs at least one world")
        if episodes < 1:
            raise ValueError("a run needs at least one episode")
        if not 0 <= start_episode < episodes or start_tick < 0:
            raise ValueError(f"cannot start at episode {start_episode} of {episodes}")
        if drain_every and start_episode % drain_every and len(envs) > 1:
            raise ValueError(f"episode {start_episode} is not a checkpoint (every {drain_every})")
        if shaping is not None and type(envs[0]).potentials is World.potentials:
            raise ValueError(f"the {envs[0].kind} world has no potential to shape rewards with")
        self.shaping = shaping
        self.envs = envs
        self.lanes = len(envs)
        self.n_agents = envs[0].n_agents
        self.episodes = episodes
        self.drain_every = drain_every if self.lanes > 1 else 0  # one lane never waits
        self.tick = start_tick
        self.started = start_episode  # the next episode to start
        self.done = start_episode  # episodes finished
        self.finished = False
        n = self.lanes
        self._episode: list[int | None] = [None] * n
        self._joint: list[Observation] = [()] * n
        self._obs: list[tuple[Observation, ...]] = [()] * n
        self._rewards: list[tuple[float, ...]] = [(0.0,) * self.n_agents] * n
        self._returns: list[list[float]] = [[0.0] * self.n_agents for _ in range(n)]
        self._shaped: list[list[float]] = [[0.0] * self.n_agents for _ in range(n)]
        self._phi: list[tuple[float, ...]] = [()] * n  # with shaping: Phi of each lane's state
        self._terminated = [False] * n
        self._truncated = [False] * n
        self._start_free()

    def _limit(self) -> int:
        """Episodes may start up to (not including) this number."""
        if not self.drain_every:
            return self.episodes
        return min(self.episodes, (self.done // self.drain_every + 1) * self.drain_every)

    def _start_free(self) -> None:
        limit = self._limit()
        for r in range(self.lanes):
            if self._episode[r] is None and self.started < limit:
                ep = self.started
                self.started += 1
                env = self.envs[r]
                self._episode[r] = ep
                self._joint[r] = env.reset(episode=ep)
                self._obs[r] = env.observations()
                self._rewards[r] = (0.0,) * self.n_agents
                self._returns[r] = [0.0] * self.n_agents
                self._terminated[r] = self._truncated[r] = False
                if self.shaping is not None:
                    self._shaped[r] = [0.0] * self.n_agents
                    self._phi[r] = env.potentials()

    def expected_nil(self) -> tuple[bool, ...]:
        """Per lane: agents answer None there this tick (idle, or its episode ended)."""
        if self.lanes == 1:  # the plain run's fast path (every tick)
            return (self._episode[0] is None or self._terminated[0] or self._truncated[0],)
        return tuple(
            e is None or t or u
            for e, t, u in zip(self._episode, self._terminated, self._truncated, strict=True)
        )

    @property
    def episode(self) -> int:
        """Episodes finished so far."""
        return self.done

    @property
    def observation(self) -> Observation:
        """Lane 0's joint observation (what viewers are shown)."""
        return self._joint[0]

    @property
    def rewards(self) -> tuple[float, ...]:
        """Each agent's reward for the step into lane 0's current state."""
        return self._rewards[0]

    def views(self) -> list[LaneViews]:
        """What each agent observes at the current tick, in every lane."""
        if self.finished:
            raise RuntimeError("the run is finished")
        if self.lanes == 1:  # the plain run's fast path: no per-lane loops
            return self._one_lane_views()
        episode = tuple(self._episode)
        step = tuple(
            0 if e is None else env.steps for e, env in zip(episode, self.envs, strict=True)
        )
        term, trunc = tuple(self._terminated), tuple(self._truncated)
        obs, rewards, tick = self._obs, self._rewards, self.tick
        # tuple.__new__ skips the named tuple's argument parsing: this runs every tick
        return [
            _new(
                LaneViews,
                (
                    tick,
                    episode,
                    step,
                    tuple(() if e is None else o[i] for e, o in zip(episode, obs, strict=True)),
                    tuple(r[i] for r in rewards),
                    term,
                    trunc,
                    None,
                ),
            )
            for i in range(self.n_agents)
        ]

    def _one_lane_views(self) -> list[LaneViews]:
        e = self._episode[0]
        tick, episode = self.tick, (e,)
        step = (0 if e is None else self.envs[0].steps,)
        term, trunc = (self._terminated[0],), (self._truncated[0],)
        rewards = self._rewards[0]
        if e is None:
            return [_new(LaneViews, (tick, episode, step, ((),), (r,), term, trunc, None))
                    for r in rewards]  # fmt: skip
        return [  # both one per agent
            _new(LaneViews, (tick, episode, step, (o,), (r,), term, trunc, None))
            for o, r in zip(self._obs[0], rewards, strict=False)
        ]

    def advance(
        self, actions: Sequence[Sequence[int | None]], *_reports: object
    ) -> list[EpisodeSummary]:
        """Apply this tick's actions (``actions[agent][lane]``); the summaries of the episodes
        that ended at this tick, in lane order."""
        if self.finished:
            raise RuntimeError("the run is finished")
        self.tick += 1
        if self.lanes == 1 and not (
            self._episode[0] is None or self._terminated[0] or self._truncated[0]
        ):  # the plain run's step (every tick but an episode's last): no lane loop
            env = self.envs[0]
            res = env.step(list(map(_first, actions)))  # type: ignore[misc]
            joint, rewards, terminated, truncated, obs = res
            self._joint[0] = joint
            self._obs[0] = obs
            ret = self._returns[0]
            for i, x in enumerate(rewards):
                ret[i] += x
            if self.shaping is not None:
                phi = env.potentials()
                rewards = self.shaping.rewards(rewards, self._phi[0], phi, terminated)
                self._phi[0] = phi
                got = self._shaped[0]
                for i, x in enumerate(rewards):
                    got[i] += x
            self._rewards[0] = rewards
            self._terminated[0] = terminated
            self._truncated[0] = truncated
            return []  # nothing ended: done (< episodes) is unchanged
        ended = []
        lane_of = (lambda r: r) if self.lanes > 1 else (lambda r: None)
        for r in range(self.lanes):
            ep = self._episode[r]
            if ep is None:
                continue
            env = self.envs[r]
            if self._terminated[r] or self._truncated[r]:
                outcome = env.outcome
                ended.append(
                    EpisodeSummary(
                        ep,
                        env.steps,
                        tuple(self._returns[r]),
                        outcome == DELIVERED,
                        outcome,
                        lane_of(r),
                        None if self.shaping is None else tuple(self._shaped[r]),
                    )
                )
                self._episode[r] = None  # idle until the next episode starts
                self._terminated[r] = self._truncated[r] = False
                self._rewards[r] = (0.0,) * self.n_agents
                self.done += 1
                continue
            res = env.step([a[r] for a in actions])  # type: ignore[misc]
            self._joint[r] = res.observation
            self._obs[r] = res.observations
            ret = self._returns[r]
            for i, x in enumerate(res.rewards):
                ret[i] += x
            if self.shaping is None:
                self._rewards[r] = res.rewards
            else:
                phi = env.potentials()
                shaped = self.shaping.rewards(res.rewards, self._phi[r], phi, res.terminated)
                self._phi[r] = phi
                self._rewards[r] = shaped
                got = self._shaped[r]
                for i, x in enumerate(shaped):
                    got[i] += x
            self._terminated[r] = res.terminated
            self._truncated[r] = res.truncated
        if self.done == self.episodes:
            self.finished = True
        elif ended:
            self._start_free()
        return ended
