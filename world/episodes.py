"""Drive a world through a run of episodes one lockstep tick at a time.

The in-process trainer and the world server share this loop, so a run is the same function
of (spec, seed) wherever its agents live.  At every tick each agent gets an
:class:`AgentView` (its own observation, its own reward for the step into it, and whether
the episode ended there) and answers with an action, or with None on the tick that ends an
episode.  Then :meth:`Lockstep.advance` steps the world, or starts the next episode.  Any
:class:`world.base.World` can be driven; episodes start where the world chooses
(``reset(episode=n)``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from world.base import DELIVERED, Observation, World


class AgentView(NamedTuple):
    tick: int
    episode: int
    step: int
    observation: tuple[int, ...]
    reward: float
    terminated: bool
    truncated: bool

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


_new = tuple.__new__


@dataclass(frozen=True)
class EpisodeSummary:
    episode: int
    steps: int
    returns: tuple[float, ...]
    delivered: bool
    outcome: str | None  # world.base.World.outcome: delivered, step-limit, collision, ...
    replica: int | None = None  # replicated runs: the replica that played it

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
        return d


class Lockstep:
    """A run of ``episodes`` episodes of ``env``, advanced one tick at a time."""

    def __init__(
        self, env: World, episodes: int, *, start_episode: int = 0, start_tick: int = 0
    ) -> None:
        """``start_episode``/``start_tick``: resume at the start of that episode, whose first
        tick is ``start_tick`` (a checkpoint; a world's episode is a function of its seed and
        the episode number, see :meth:`world.base.World.reset`, so nothing else of the world
        needs restoring)."""
        if episodes < 1:
            raise ValueError("a run needs at least one episode")
        if not 0 <= start_episode < episodes or start_tick < 0:
            raise ValueError(f"cannot start at episode {start_episode} of {episodes}")
        self.env = env
        self.episodes = episodes
        self.tick = start_tick
        self.episode = start_episode
        self.finished = False
        self._start_episode()

    def _start_episode(self) -> None:
        self._joint = self.env.reset(episode=self.episode)
        self._obs = self.env.observations()
        self._rewards: tuple[float, ...] = (0.0,) * self.env.n_agents
        self._returns = [0.0] * self.env.n_agents
        self._terminated = False
        self._truncated = False

    @property
    def done(self) -> bool:
        """True on the tick that ends an episode (agents answer it with None)."""
        return self._terminated or self._truncated

    @property
    def observation(self) -> Observation:
        """The joint observation of the current tick (for viewers)."""
        return self._joint

    @property
    def rewards(self) -> tuple[float, ...]:
        """Each agent's reward for the step into the current tick."""
        return self._rewards

    def views(self) -> list[AgentView]:
        """What each agent observes at the current tick."""
        if self.finished:
            raise RuntimeError("the run is finished")
        # tuple.__new__ skips the named tuple's argument parsing: this runs every tick
        return [
            _new(
                AgentView,
                (self.tick, self.episode, self.env.steps, o, r, self._terminated, self._truncated),
            )
            for o, r in zip(self._obs, self._rewards, strict=False)  # both: one per agent
        ]

    def advance(self, actions: Sequence[int | None]) -> EpisodeSummary | None:
        """Apply this tick's actions; returns the episode's summary on its last tick."""
        if self.finished:
            raise RuntimeError("the run is finished")
        self.tick += 1
        if self.done:
            outcome = self.env.outcome
            summary = EpisodeSummary(
                self.episode, self.env.steps, tuple(self._returns), outcome == DELIVERED, outcome
            )
            if self.episode + 1 < self.episodes:
                self.episode += 1
                self._start_episode()
            else:
                self.finished = True
            return summary
        res = self.env.step(actions)  # type: ignore[arg-type]
        self._joint = res.observation
        self._obs = res.observations
        self._rewards = res.rewards
        for i, r in enumerate(res.rewards):
            self._returns[i] += r
        self._terminated = res.terminated
        self._truncated = res.truncated
        return None


class ReplicaViews(NamedTuple):
    """What one agent observes at a tick of a replicated run: one entry per replica, in
    replica order; ``episode[r]`` is None where replica r runs no episode this tick (it
    waits for a checkpoint, or the run's last episodes)."""

    tick: int
    episode: tuple[int | None, ...]
    step: tuple[int, ...]
    observation: tuple[Observation, ...]  # () where idle
    reward: tuple[float, ...]
    terminated: tuple[bool, ...]
    truncated: tuple[bool, ...]


class ReplicatedLockstep:
    """``episodes`` episodes of the task played in ``len(envs)`` independent copies at once.

    Every replica runs its own episodes: when one ends (the tick that ends it is answered
    with None, as in :class:`Lockstep`), the replica starts the run's next episode at the
    next tick.  Episodes are numbered in the order they start (replica order within a tick),
    so replica r's first episode is r; each is reset with its own number, so a world whose
    episodes depend on ``(seed, episode)`` gives every replica different starts.  Episodes
    finish in the order they end (replica order within a tick); :meth:`advance` returns
    their summaries in that order.

    ``drain_every`` (the checkpoint interval, in episodes): episodes are started in blocks of
    that many; a replica that ends an episode of a block while others still play theirs
    waits until the whole block is done, so that a checkpoint (taken when ``done`` reaches a
    multiple of ``drain_every``) falls between episodes everywhere and is all the run's
    state: (episodes done, next tick), as with one replica.
    """

    def __init__(
        self,
        envs: Sequence[World],
        episodes: int,
        *,
        drain_every: int = 0,
        start_episode: int = 0,
        start_tick: int = 0,
    ) -> None:
        if not envs:
            raise ValueError("a replicated run needs at least one world")
        if episodes < 1:
            raise ValueError("a run needs at least one episode")
        if not 0 <= start_episode < episodes or start_tick < 0:
            raise ValueError(f"cannot start at episode {start_episode} of {episodes}")
        if drain_every and start_episode % drain_every:
            raise ValueError(f"episode {start_episode} is not a checkpoint (every {drain_every})")
        self.envs = list(envs)
        self.replicas = len(self.envs)
        self.n_agents = self.envs[0].n_agents
        self.episodes = episodes
        self.drain_every = drain_every
        self.tick = start_tick
        self.started = start_episode  # the next episode to start
        self.done = start_episode  # episodes finished
        self.finished = False
        n = self.replicas
        self._episode: list[int | None] = [None] * n
        self._joint: list[Observation] = [()] * n
        self._obs: list[tuple[Observation, ...]] = [()] * n
        self._rewards: list[tuple[float, ...]] = [(0.0,) * self.n_agents] * n
        self._returns: list[list[float]] = [[0.0] * self.n_agents for _ in range(n)]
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
        for r in range(self.replicas):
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

    def ending(self) -> tuple[bool, ...]:
        """Per replica: this tick ends its episode (agents answer None there, and where the
        replica is idle)."""
        return tuple(t or u for t, u in zip(self._terminated, self._truncated, strict=True))

    @property
    def episode(self) -> int:
        """Episodes finished so far (with one world, :attr:`Lockstep.episode` is the one in
        play, which is the same number)."""
        return self.done

    @property
    def observation(self) -> Observation:
        """Replica 0's joint observation (what viewers are shown)."""
        return self._joint[0]

    @property
    def rewards(self) -> tuple[float, ...]:
        return self._rewards[0]

    def views(self) -> list[ReplicaViews]:
        """What each agent observes at the current tick, in every replica."""
        if self.finished:
            raise RuntimeError("the run is finished")
        episode = tuple(self._episode)
        step = tuple(
            0 if e is None else env.steps for e, env in zip(episode, self.envs, strict=True)
        )
        term, trunc = tuple(self._terminated), tuple(self._truncated)
        out = []
        for i in range(self.n_agents):
            out.append(
                ReplicaViews(
                    self.tick,
                    episode,
                    step,
                    tuple(
                        () if e is None else o[i] for e, o in zip(episode, self._obs, strict=True)
                    ),
                    tuple(r[i] for r in self._rewards),
                    term,
                    trunc,
                )
            )
        return out

    def advance(self, actions: Sequence[Sequence[int | None]]) -> list[EpisodeSummary]:
        """Apply this tick's actions (``actions[agent][replica]``); the summaries of the
        episodes that ended at this tick, in replica order."""
        if self.finished:
            raise RuntimeError("the run is finished")
        self.tick += 1
        ended = []
        for r in range(self.replicas):
            ep = self._episode[r]
            if ep is None:
                continue
            env = self.envs[r]
            if self._terminated[r] or self._truncated[r]:
                outcome = env.outcome
                ended.append(
                    EpisodeSummary(
                        ep, env.steps, tuple(self._returns[r]), outcome == DELIVERED, outcome, r
                    )
                )
                self._episode[r] = None
                self.done += 1
                continue
            res = env.step([a[r] for a in actions])  # type: ignore[misc]
            self._joint[r] = res.observation
            self._obs[r] = res.observations
            self._rewards[r] = res.rewards
            ret = self._returns[r]
            for i, x in enumerate(res.rewards):
                ret[i] += x
            self._terminated[r] = res.terminated
            self._truncated[r] = res.truncated
        if self.done == self.episodes:
            self.finished = True
        elif ended:
            self._start_free()
        return ended
