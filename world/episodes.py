"""Drive a world through a run of episodes one lockstep tick at a time, in L lanes.

The in-process trainer and the world server share this loop, so a run is the same function
of (spec, seed) wherever its agents live.  Every tick carries L **lanes**, independent
copies of the task stepped together (L = 1 for a plain run, the replicas of
``[world] replicas``).  At every tick each agent gets one :class:`world.lanes.LaneViews` (in
every lane:
its own observation, its own reward for the step into it, and whether the episode ended
there) and answers one action per lane, None on the tick that ends a lane's episode and
where a lane is idle.  Then :meth:`Lockstep.advance` steps every lane, or starts its next
episode.  Any :class:`world.base.World` can be driven; episodes start where the world
chooses (``reset(episode=n)``).

The evaluation phase (:class:`world.evaluation.EvaluationLoop`) is the same kind of loop
with another *schedule* (which start a lane plays next, no learning): both are a
:class:`world.lanes.Schedule`, all a driver needs (the world server's tick driver,
``deploy.local.play``), and keep their lanes in :class:`world.lanes.Lanes`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from world.base import DELIVERED, Observation, World
from world.lanes import Lanes
from world.shaping import PotentialShaping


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


class Lockstep(Lanes):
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
        super().__init__(envs, start_tick)
        self.shaping = shaping
        self.episodes = episodes
        self.drain_every = drain_every if self.lanes > 1 else 0  # one lane never waits
        self.started = start_episode  # the next episode to start
        self.done = start_episode  # episodes finished
        n = self.lanes
        self._joint: list[Observation] = [()] * n
        self._returns: list[list[float]] = [[0.0] * self.n_agents for _ in range(n)]
        self._shaped: list[list[float]] = [[0.0] * self.n_agents for _ in range(n)]
        self._phi: list[tuple[float, ...]] = [()] * n  # with shaping: Phi of each lane's state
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
                self._joint[r] = env.reset(episode=ep)
                self._begin(r, ep, env.observations())
                self._returns[r] = [0.0] * self.n_agents
                self._shaped[r] = [0.0] * self.n_agents
                if self.shaping is not None:
                    self._phi[r] = env.potentials()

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

    def advance(
        self,
        actions: Sequence[Sequence[int | None]],
        answered: int = 0,
        failures: Mapping[str, int] | None = None,
    ) -> list[EpisodeSummary]:
        """Apply this tick's actions (``actions[agent][lane]``; training asks no approximator:
        ``answered`` and ``failures`` are 0 and none); the summaries of the episodes that
        ended at this tick, in lane order."""
        if self.finished:
            raise RuntimeError(self._over)
        self.tick += 1
        ended = []
        r = -1  # lane r (no enumerate: building an iterator costs more than a lane's work)
        for joint in zip(*actions):  # noqa: B905 (every agent's action in lane r)
            r += 1
            ep = self._episode[r]
            if ep is None:
                continue
            env = self.envs[r]
            if self._terminated[r] or self._truncated[r]:  # its episode ended at the last tick
                outcome = env.outcome
                ended.append(
                    EpisodeSummary(
                        ep,
                        env.steps,
                        tuple(self._returns[r]),
                        outcome == DELIVERED,
                        outcome,
                        r if self.lanes > 1 else None,
                        None if self.shaping is None else tuple(self._shaped[r]),
                    )
                )
                self._idle(r)
                self.done += 1
                continue
            res = self._step_lane(r, joint)
            self._joint[r] = res.observation
            ret = self._returns[r]
            i = 0
            for x in res.rewards:
                ret[i] += x
                i += 1  # noqa: SIM113 (see r)
            if self.shaping is not None:
                phi = env.potentials()
                shaped = self.shaping.rewards(res.rewards, self._phi[r], phi, res.terminated)
                self._phi[r] = phi
                self._rewards[r] = shaped  # what the agents are shown
                got = self._shaped[r]
                i = 0
                for x in shaped:
                    got[i] += x
                    i += 1  # noqa: SIM113 (see r)
        if ended:
            if self.done == self.episodes:
                self.finished = True
            else:
                self._start_free()
        return ended
