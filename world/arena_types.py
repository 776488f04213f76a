"""The arena's vocabulary (paper section 4.2): its actions, the robot, its rewards and
outcomes, the start and observation modes, and the room (:class:`ArenaLayout`, read from a
layout file by :func:`load_arena`); no rules and no physics (no pymunk).  :mod:`world.arena`
(the rules), :mod:`world.arena_physics` (the room in pymunk) and :mod:`world.arena_sensing`
(eq. 25's readings) build on it.  Units are millimetres, seconds and degrees; x runs right,
y up, the origin is the room's bottom-left corner."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from world.base import Start
from world.layout_files import builtin_names, read_layout_toml

# the four actions of section 4.2, and what each does in free space
FORWARD, TURN_CW, TURN_CCW, STAND = range(4)
ACTION_NAMES = ("forward", "turn-cw", "turn-ccw", "stand")
N_ACTIONS = 4
FORWARD_MM = 50.0
TURN_DEG = 25.0

ROBOT_DIAMETER = 130.0  # Khepera III (five ultrasonic sensors, Figure 9)
ROBOT_RADIUS = ROBOT_DIAMETER / 2
ROBOT_MASS = 0.69  # kg, Khepera III
BOX_MASS = 2.0  # kg
DT = 0.04  # seconds per physics step
SUBSTEPS = 5  # physics steps per action

GRASP_REWARD = 1.0
DELIVERY_REWARD = 10.0
COLLISION = "collision"  # the arena's own terminal outcome (world.base.World.outcome)
MAX_AGENTS = 8
OBSERVATIONS = ("joint", "local")
START_MODES = ("random", "tests", "mix")  # and every named start of the layout
MIX_TESTS_SHARE = 0.25  # starts = "mix": the default share of episodes from the tests
# random starts: rims this far from walls, obstacles and the box, and from each other, so that
# no start is within four moves (50 mm each, robots closing at 100 mm a step) of a collision
START_CLEARANCE = 210.0
START_SEPARATION = 410.0

Rect = tuple[float, float, float, float]  # x0, x1, y0, y1


@dataclass(frozen=True)
class ArenaLayout:
    """A room: size, the box's footprint, the goal region, obstacles, named start sets."""

    name: str
    target: Rect
    goal: Rect
    obstacles: tuple[tuple[tuple[float, float], ...], ...] = ()
    starts: dict[str, Start] = field(default_factory=dict)
    width: float = 1800.0
    height: float = 3000.0

    def __post_init__(self) -> None:
        w, h = self.width, self.height
        if not (500 <= w <= 100_000 and 500 <= h <= 100_000):
            raise ValueError(f"arena {self.name!r}: size {w} x {h} mm outside 500..100,000")
        for what, (x0, x1, y0, y1) in (("target", self.target), ("goal", self.goal)):
            if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
                raise ValueError(f"arena {self.name!r}: {what} {[x0, x1, y0, y1]} not in the room")
        for k, poly in enumerate(self.obstacles):
            if len(poly) < 3:
                raise ValueError(f"arena {self.name!r}: obstacles[{k}] needs at least 3 points")
            for x, y in poly:
                if not (0 <= x <= w and 0 <= y <= h):
                    raise ValueError(f"arena {self.name!r}: obstacles[{k}] point {[x, y]} outside")
        for name, start in self.starts.items():
            for pose in start:
                if len(pose) != 3 or not (0 < pose[0] < w and 0 < pose[1] < h):
                    raise ValueError(
                        f"arena {self.name!r}: starts.{name} pose {list(pose)} is not "
                        "[x, y, heading] inside the room"
                    )

    @property
    def target_centre(self) -> tuple[float, float]:
        x0, x1, y0, y1 = self.target
        return (x0 + x1) / 2, (y0 + y1) / 2

    @property
    def goal_centre(self) -> tuple[float, float]:
        x0, x1, y0, y1 = self.goal
        return (x0 + x1) / 2, (y0 + y1) / 2

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "target": list(self.target),
            "goal": list(self.goal),
            "obstacles": [[list(p) for p in poly] for poly in self.obstacles],
            "starts": {k: [list(p) for p in v] for k, v in self.starts.items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> ArenaLayout:
        try:
            return cls(
                name=str(d.get("name", "custom")),
                width=float(d.get("width", 1800.0)),
                height=float(d.get("height", 3000.0)),
                target=_rect(d["target"], "target"),
                goal=_rect(d["goal"], "goal"),
                obstacles=tuple(
                    tuple((float(p[0]), float(p[1])) for p in poly)
                    for poly in d.get("obstacles", [])
                ),
                starts={
                    str(k): tuple(tuple(float(c) for c in pose) for pose in v)
                    for k, v in d.get("starts", {}).items()
                },
            )
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"malformed arena layout: {exc!r}") from exc


def _rect(v: Sequence[float], what: str) -> Rect:
    if len(v) != 4:
        raise ValueError(f"{what} is [x0, x1, y0, y1], got {v!r}")
    x0, x1, y0, y1 = (float(c) for c in v)
    return x0, x1, y0, y1


def builtin_arenas() -> list[str]:
    return builtin_names("arenas")


def load_arena(name_or_path: str | Path) -> ArenaLayout:
    """A built-in arena by name (``paper``) or an arena TOML file by path."""
    return ArenaLayout.from_dict(read_layout_toml(name_or_path, "arenas", "arena layout"))
