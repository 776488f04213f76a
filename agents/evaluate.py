"""Greedy rollouts of a team of robots (the joint policy of eq. 26), in any world, one
episode at a time in this process (the evaluation phase's lanes are
:class:`agents.policy.Greedy`'s)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from agents.policy import LoopEscape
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
    escape: bool = False,
) -> Rollout:
    """Run one episode with every robot acting greedily on its own observation
    (:meth:`Robot.greedy_action`: its fallback answers where the table does not know the
    state), from ``start`` (None: the world's reference start); ``env.max_steps`` bounds it.
    With ``frames`` the world's frames are kept too (where the arena's robots went);
    ``escape``: each robot leaves greedy loops (:class:`agents.policy.LoopEscape`)."""
    joint = env.reset(env.reference_start() if start is None else start)
    obs = env.observations()
    path = [joint]
    seen = [env.frame()] if frames else []
    escapes = [LoopEscape(env.n_actions) for _ in robots] if escape else None
    while True:
        acts = [r.greedy_action(o) for r, o in zip(robots, obs, strict=True)]
        if escapes is not None:
            acts = [e(o, a) for e, o, a in zip(escapes, obs, acts, strict=True)]
        res = env.step(acts)
        obs = res.observations
        path.append(res.observation)
        if frames:
            seen.append(env.frame())
        if res.terminated or res.truncated:
            outcome = env.outcome
            return Rollout(outcome == DELIVERED, env.steps, tuple(path), outcome, tuple(seen))
