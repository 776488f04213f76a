"""Greedy evaluation of a team of robots (the joint policy of eq. 26), in any world."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from agents.robot import Robot
from world.base import DELIVERED, Start, World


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
