"""What an arena robot senses, eq. 25: from distances and angles to its 8 values
[l1..l5, d, p, g], and the team's observations.  Pure functions of plain numbers (no pymunk,
no numpy), so that anything that measures a robot's ranges, its distance and bearing to the
box and its grasp (the arena's physics, a simulator, a real robot) observes as the paper does.

* **l1..l5** (:func:`range_reading`): the five range sensors at :data:`SENSOR_ANGLES` from
  the heading, left to right, each the distance from the robot's rim to what the ray meets:
  0 near (below :data:`NEAR_MM`), 1 medium (below :data:`FAR_MM`), 2 far (or nothing).
* **d** (:func:`distance_bin`): 0..8, the gap between the robot's rim and the box (once it
  holds: the box's centre to the goal region, :func:`goal_distance`) at
  :data:`DISTANCE_EDGES`.
* **p** (:func:`bearing_bin`): 0..8, the signed bearing (:func:`bearing_deg`, left positive)
  from the heading to the box's centre (once it holds: the goal's centre) in 40-degree bins,
  4 straight ahead (-20..20), 0 and 8 behind.
* **g**: 1 while the robot holds the box.

:func:`robot_values` makes one robot's 8 values; :func:`team_observations` the joint
observation (every robot's 8 values in agent order) and each robot's own: the joint one,
or with ``"local"`` its own 8 values and its teammates' grasp flags.
:func:`observation_spaces` gives the spaces of both.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

from world.base import Observation
from world.spaces import MultiDiscrete

SENSOR_ANGLES = (90.0, 45.0, 0.0, -45.0, -90.0)  # degrees from the heading, left to right
NEAR_MM, FAR_MM = 100.0, 300.0  # range readings: 0 below NEAR, 1 below FAR, 2 beyond
DISTANCE_EDGES = (50.0, 100.0, 200.0, 350.0, 500.0, 750.0, 1000.0, 1500.0)  # d bins, mm
BEARING_BIN_DEG = 40.0  # p bins: nine of 40 degrees, 4 straight ahead
VALUES_PER_ROBOT = 8  # l1..l5, d, p, g
# each value's largest reading (the smallest is 0): five ranges, d, p, g
VALUE_HIGHS = (2,) * len(SENSOR_ANGLES) + (len(DISTANCE_EDGES), 8, 1)

Rect = tuple[float, float, float, float]  # x0, x1, y0, y1


def range_reading(mm: float) -> int:
    """l of eq. 25: 0 near (< 100 mm), 1 medium (< 300 mm), 2 far (``math.inf``: nothing)."""
    return 0 if mm < NEAR_MM else (1 if mm < FAR_MM else 2)


def distance_bin(mm: float) -> int:
    """d of eq. 25: 0 below 50 mm ... 8 from 1,500 mm (:data:`DISTANCE_EDGES`)."""
    return bisect.bisect_right(DISTANCE_EDGES, mm)


def bearing_bin(deg: float) -> int:
    """p of eq. 25 for a signed bearing in degrees (left positive, any turn): 4 for -20..20."""
    b = int(((deg + 180.0) % 360.0) // BEARING_BIN_DEG)
    return 8 if b > 8 else b


def bearing_deg(x: float, y: float, heading_rad: float, tx: float, ty: float) -> float:
    """The signed bearing in degrees (left positive, not wrapped) from a robot at (x, y)
    heading ``heading_rad`` (counter-clockwise from +x) to the point (tx, ty)."""
    return math.degrees(math.atan2(ty - y, tx - x) - heading_rad)


def goal_distance(goal: Rect, x: float, y: float) -> float:
    """The distance from (x, y) to the goal region [x0, x1, y0, y1] (0 inside it)."""
    x0, x1, y0, y1 = goal
    return math.hypot(max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1))


def robot_values(
    ranges_mm: Sequence[float], distance_mm: float, bearing: float, holding: bool
) -> list[int]:
    """One robot's 8 values of eq. 25 from its five range distances (rim to hit, mm;
    ``math.inf`` where a ray meets nothing), its distance d (mm) and bearing p (degrees) to
    the box (while holding: to the goal), and whether it holds."""
    if len(ranges_mm) != len(SENSOR_ANGLES):
        raise ValueError(f"{len(SENSOR_ANGLES)} range readings, got {len(ranges_mm)}")
    return [
        *map(range_reading, ranges_mm),
        distance_bin(distance_mm),
        bearing_bin(bearing),
        1 if holding else 0,
    ]


def team_observations(
    rows: Sequence[Sequence[int]], mode: str = "joint"
) -> tuple[Observation, tuple[Observation, ...]]:
    """The joint observation (every robot's :func:`robot_values` row, in agent order) and
    each robot's observation: the joint one (``"joint"``), or its own row and its teammates'
    grasp flags in agent order (``"local"``)."""
    if len(rows) == 2:  # the usual team: no loops over the rows (every step)
        row0, row1 = rows
        joint = (*row0, *row1)
        if mode == "joint":
            return joint, (joint, joint)
        return joint, ((*row0, row1[7]), (*row1, row0[7]))
    joint = tuple(v for row in rows for v in row)
    if mode == "joint":
        return joint, (joint,) * len(rows)
    flags = [row[7] for row in rows]
    return joint, tuple(
        (*row, *(f for j, f in enumerate(flags) if j != i)) for i, row in enumerate(rows)
    )


def observation_spaces(n_agents: int, mode: str = "joint") -> tuple[MultiDiscrete, MultiDiscrete]:
    """The joint observation's space (``state_space``) and one robot's (``observation_space``,
    the same space with ``"joint"``), as :func:`team_observations` makes them."""
    joint = MultiDiscrete((0,) * (VALUES_PER_ROBOT * n_agents), VALUE_HIGHS * n_agents)
    if mode == "joint":
        return joint, joint
    flags = (1,) * (n_agents - 1)  # the teammates' grasp flags
    own = MultiDiscrete((0,) * (VALUES_PER_ROBOT + n_agents - 1), VALUE_HIGHS + flags)
    return joint, own
