"""Potential-based reward shaping for training (ours, not the paper's).

The paper rewards the arena's robots for a grasp (1) and a delivery (10) only (section 4.2),
and with Table 4's exploration those rewards almost never arrive (docs/arena.md).  Shaping
adds to every training reward the change of a *potential* Phi of the state::

    r' = r + scale * (gamma * Phi(s') - Phi(s)),      Phi(s') = 0 when s' is terminal

which leaves the optimal policy of the task unchanged (Ng, Harada and Russell, "Policy
invariance under reward transformations", ICML 1999): along any episode the added terms
telescope to ``scale * (gamma^T Phi(s_T) - Phi(s_0))`` discounted, a quantity no choice of
actions after the start can change when the episode ends in a terminal state.  Only the
learners see r'; the task's own rewards are logged beside it and every evaluation is greedy
(eq. 26) on the unshaped task.

The arena's potential, per robot (:func:`arena_potential`): before it grasps,
``1 - min(gap, 3000) / 3000`` with ``gap`` the distance from the robot's rim to the box;
while it holds, ``2 - min(distance, 600) / 600`` with ``distance`` from the box's centre to
the goal region.  So a grasp raises Phi to at least 1, and carrying the box home raises it
to 2.  Distances are the true ones (before any sensor noise).

Pure functions and a small value class; :class:`world.episodes.Lockstep` applies them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

GAP_SCALE_MM = 3000.0  # before a grasp: the gap to the box counts up to this far
GOAL_SCALE_MM = 600.0  # while holding: the box's distance to the goal counts up to this far
SHAPINGS = ("none", "potential")


def arena_potential(holding: bool, distance_mm: float) -> float:
    """Phi of one arena robot: ``distance_mm`` is the gap from its rim to the box (not
    holding) or the box's distance to the goal region (holding)."""
    if holding:
        return 2.0 - min(max(distance_mm, 0.0), GOAL_SCALE_MM) / GOAL_SCALE_MM
    return 1.0 - min(max(distance_mm, 0.0), GAP_SCALE_MM) / GAP_SCALE_MM


def shaped_reward(
    reward: float, phi: float, phi_next: float, gamma: float, scale: float, terminal: bool
) -> float:
    """``reward + scale * (gamma * Phi(s') - Phi(s))``, Phi(s') taken as 0 if terminal."""
    return reward + scale * (gamma * (0.0 if terminal else phi_next) - phi)


@dataclass(frozen=True)
class PotentialShaping:
    """Shaping with the learners' discount ``gamma`` (the theorem needs the same one) and a
    factor ``scale`` on the potential."""

    gamma: float
    scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"shaping needs a discount in [0, 1], got {self.gamma}")
        if not 0.0 < self.scale <= 1000.0:
            raise ValueError(f"reward.shaping_scale must be in (0, 1000], got {self.scale}")

    def rewards(
        self,
        rewards: Sequence[float],
        phi: Sequence[float],
        phi_next: Sequence[float],
        terminal: bool,
    ) -> tuple[float, ...]:
        """Every agent's shaped reward for one step."""
        g, k = self.gamma, self.scale
        return tuple(
            [  # shaped_reward, inline (every training step)
                r + k * (g * (0.0 if terminal else q) - p)
                for r, p, q in zip(rewards, phi, phi_next, strict=True)
            ]
        )


def discounted_return(rewards: Sequence[float], gamma: float) -> float:
    """sum_t gamma^t r_t (the telescoping identity's left-hand side, for tests and studies)."""
    total, w = 0.0, 1.0
    for r in rewards:
        total += w * r
        w *= gamma
    return total
