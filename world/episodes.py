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

    def to_dict(self) -> dict:
        return {
            "episode": self.episode,
            "steps": self.steps,
            "returns": list(self.returns),
            "delivered": self.delivered,
            "outcome": self.outcome,
        }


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
