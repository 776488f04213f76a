"""The grid task's vocabulary: its actions, grasp values, map (:class:`Layout`) and state
(:class:`GridState`); no rules.  :mod:`world.grid` (the rules) and :mod:`world.solver` (the
exact search) both build on it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

LEFT, RIGHT, DOWN, UP, STAND = range(5)
ACTION_NAMES = ("left", "right", "down", "up", "stand")
N_ACTIONS = 5

FREE, HOLD_LEFT, HOLD_RIGHT, HOLD_BELOW, HOLD_ABOVE = range(5)
GRASP_NAMES = ("free", "left", "right", "below", "above")


def grasp_sides(n_agents: int) -> int:
    """How many sides of the target can be held: left/right, then below, then above."""
    return max(2, n_agents)


@dataclass(frozen=True)
class Layout:
    """A grid map: size, home row, target cell, obstacle cells and agent start cells."""

    name: str
    target: tuple[int, int]
    obstacles: frozenset[tuple[int, int]]
    starts: tuple[tuple[int, int], ...]
    width: int = 8
    height: int = 7
    home_row: int = 7

    def __post_init__(self) -> None:
        w, h = self.width, self.height
        if not (3 <= w <= 64 and 3 <= h <= 64):
            raise ValueError(f"layout {self.name!r}: size {w}x{h} outside 3..64")
        if not 1 <= self.home_row <= h:
            raise ValueError(f"layout {self.name!r}: home_row {self.home_row} outside 1..{h}")
        cells = [self.target, *self.obstacles, *self.starts]
        for x, y in cells:
            if not (1 <= x <= w and 1 <= y <= h):
                raise ValueError(f"layout {self.name!r}: cell ({x}, {y}) outside the grid")
        if self.target in self.obstacles:
            raise ValueError(f"layout {self.name!r}: the target is on an obstacle")
        if self.target[1] == self.home_row:
            raise ValueError(f"layout {self.name!r}: the target starts in the home row")
        if len(set(self.starts)) != len(self.starts):
            raise ValueError(f"layout {self.name!r}: two agents start on one cell")
        for s in self.starts:
            if s in self.obstacles or s == self.target:
                raise ValueError(f"layout {self.name!r}: start {s} is not a free cell")
        if not self.starts:
            raise ValueError(f"layout {self.name!r}: no start cells")

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "home_row": self.home_row,
            "target": list(self.target),
            "obstacles": [list(c) for c in sorted(self.obstacles)],
            "starts": [list(c) for c in self.starts],
        }

    @classmethod
    def from_dict(cls, d: dict) -> Layout:
        """A layout from its TOML table; ValueError naming the field that is wrong."""
        known = {"name", "width", "height", "home_row", "target", "obstacles", "starts"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown key(s) {unknown}; known: {sorted(known)}")
        for key in ("target", "starts"):
            if key not in d:
                raise ValueError(f"missing {key!r}")
        name = d.get("name", "custom")
        if not isinstance(name, str):
            raise ValueError(f"name must be a string, got {name!r}")
        width = _int_field(d, "width", 8)
        height = _int_field(d, "height", 7)
        obstacles, starts = d.get("obstacles", []), d["starts"]
        for key, cells in (("obstacles", obstacles), ("starts", starts)):
            if not isinstance(cells, list):
                raise ValueError(f"{key} must be a list of [x, y] cells, got {cells!r}")
        return cls(
            name=name,
            width=width,
            height=height,
            home_row=_int_field(d, "home_row", height),
            target=_cell(d["target"], "target"),
            obstacles=frozenset(_cell(c, f"obstacles[{i}]") for i, c in enumerate(obstacles)),
            starts=tuple(_cell(c, f"starts[{i}]") for i, c in enumerate(starts)),
        )


def _int_field(d: dict, key: str, default: int) -> int:
    v = d.get(key, default)
    if v.__class__ is not int:
        raise ValueError(f"{key} must be an integer, got {v!r}")
    return v


def _cell(c: Sequence[int], where: str = "cell") -> tuple[int, int]:
    if not isinstance(c, list | tuple) or len(c) != 2 or any(v.__class__ is not int for v in c):
        raise ValueError(f"{where} must be a cell [x, y] of two integers, got {c!r}")
    return c[0], c[1]


@dataclass(frozen=True)
class GridState:
    """Everything that determines the future of an episode (for solvers and tests)."""

    cells: tuple[tuple[int, int], ...]
    grasps: tuple[int, ...]
    target: tuple[int, int]
    steps: int = 0
