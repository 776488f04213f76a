"""Eq. 25's observation from a step's readings, in the arena's units (pure: no rclpy).

Robot a's state is [l_a1..l_a5, d_a, p_a, g_a] (section 4.2, :mod:`world.arena`): the five
sonar readings binned by :func:`world.arena.range_reading`, the gap between the robot's rim
and the box (once it holds: the box's distance to the goal region) binned by
:func:`world.arena.distance_bin`, the bearing to the box's centre (once it holds: to the
goal's centre) binned by :func:`world.arena.bearing_bin`, and the grasp flag.  The same
binning functions as the arena's, on numbers measured by robots instead of by the physics:
ranges from sensor_msgs/Range, poses from nav_msgs/Odometry and the box's PoseStamped.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from world.arena import ROBOT_RADIUS, bearing_bin, distance_bin, range_reading
from world.base import Observation

Rect = tuple[float, float, float, float]


@dataclass(frozen=True)
class RobotReading:
    """One robot's readings at one step (mm, radians; ranges from the rim, +inf: nothing
    seen, -inf: too close to measure)."""

    ranges: tuple[float, ...]
    x: float
    y: float
    yaw: float
    grasp: bool
    bumper: bool


@dataclass(frozen=True)
class StepReadings:
    """Every robot's readings and the box's pose (x, y mm, yaw rad) at one stamp (ns)."""

    stamp: int
    robots: tuple[RobotReading, ...]
    box: tuple[float, float, float]


def box_gap(
    px: float, py: float, box: tuple[float, float, float], size: tuple[float, float]
) -> float:
    """Signed distance (mm) from (px, py) to the surface of the box (a ``size`` rectangle
    posed at ``box``): negative inside."""
    bx, by, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = px - bx, py - by
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    qx, qy = abs(lx) - size[0] / 2, abs(ly) - size[1] / 2
    if qx <= 0 and qy <= 0:
        return max(qx, qy)
    return math.hypot(max(qx, 0.0), max(qy, 0.0))


def goal_distance(x: float, y: float, goal: Rect) -> float:
    """Distance (mm) from (x, y) to the goal region (0 inside)."""
    x0, x1, y0, y1 = goal
    return math.hypot(max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1))


def in_goal(x: float, y: float, goal: Rect) -> bool:
    x0, x1, y0, y1 = goal
    return x0 <= x <= x1 and y0 <= y <= y1


def rows(
    step: StepReadings, box_size: tuple[float, float], goal: Rect
) -> tuple[list[list[int]], list[float]]:
    """Every robot's 8 values of eq. 25 and the distances its d bins (the shaping's)."""
    gx0, gx1, gy0, gy1 = goal
    gx, gy = (gx0 + gx1) / 2, (gy0 + gy1) / 2
    bx, by, _ = step.box
    out, dists = [], []
    for r in step.robots:
        if r.grasp:
            dist, tx, ty = goal_distance(bx, by, goal), gx, gy
        else:
            dist, tx, ty = box_gap(r.x, r.y, step.box, box_size) - ROBOT_RADIUS, bx, by
        bearing = math.degrees(math.atan2(ty - r.y, tx - r.x) - r.yaw)
        row = [range_reading(mm) for mm in r.ranges]
        row += [distance_bin(dist), bearing_bin(bearing), 1 if r.grasp else 0]
        out.append(row)
        dists.append(dist)
    return out, dists


def observations(
    agent_rows: Sequence[Sequence[int]], mode: str
) -> tuple[Observation, tuple[Observation, ...]]:
    """The joint observation and each agent's (``joint``: all of it; ``local``: its own 8
    values and its teammates' grasp flags), as :class:`world.arena.Arena` builds them."""
    joint = tuple(v for row in agent_rows for v in row)
    n = len(agent_rows)
    if mode == "joint":
        return joint, (joint,) * n
    flags = [row[7] for row in agent_rows]
    return joint, tuple(
        (*row, *(f for j, f in enumerate(flags) if j != i)) for i, row in enumerate(agent_rows)
    )
