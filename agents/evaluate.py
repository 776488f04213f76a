"""Greedy evaluation of a team of robots (the joint policy of eq. 26)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from agents.robot import Robot
from world.grid import GridTransport


@dataclass(frozen=True)
class Rollout:
    delivered: bool
    steps: int
    observations: tuple[tuple[int, ...], ...]  # the path, first observation included


def greedy_rollout(
    env: GridTransport,
    robots: Sequence[Robot],
    starts: Sequence[tuple[int, int]] | None = None,
) -> Rollout:
    """Run one episode with every robot acting greedily; ``env.max_steps`` bounds it."""
    obs = env.reset(starts)
    path = [obs]
    while True:
        res = env.step([r.greedy_action(obs) for r in robots])
        obs = res.observation
        path.append(obs)
        if res.terminated or res.truncated:
            return Rollout(res.terminated, env.steps, tuple(path))
