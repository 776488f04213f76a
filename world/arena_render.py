"""The arena as text (``Arena.render_ansi``, PettingZoo's ``render_mode="ansi"``): the room
top first, one character a cell."""

from __future__ import annotations

import math
from collections.abc import Sequence

import pymunk

from world.arena_physics import CAT_BOX, STATICS
from world.arena_types import ArenaLayout

_STATICS = pymunk.ShapeFilter(mask=STATICS)
_BOX = pymunk.ShapeFilter(mask=CAT_BOX)


def draw_room(
    space: pymunk.Space,
    layout: ArenaLayout,
    poses: Sequence[tuple[float, float, float]],
    held: Sequence[bool],
    step: int,
    cell: float = 100.0,
) -> str:
    """The room of ``space`` as text, top first, ``cell`` mm a character: '#' walls and
    obstacles, '=' the goal region, 'T' the box, digits the robots at ``poses``; then a
    legend line: the step, each robot's heading and whether it holds."""
    cols, rows = math.ceil(layout.width / cell), math.ceil(layout.height / cell)
    where = {}
    for i, (x, y, _) in enumerate(poses):
        where[(min(cols - 1, int(x // cell)), min(rows - 1, int(y // cell)))] = str(i + 1)
    gx0, gx1, gy0, gy1 = layout.goal
    lines = []
    for row in range(rows - 1, -1, -1):
        chars = []
        for col in range(cols):
            x, y = col * cell, row * cell
            bb = pymunk.BB(x + 1.0, y + 1.0, x + cell - 1.0, y + cell - 1.0)
            if (col, row) in where:
                chars.append(where[(col, row)])
            elif space.bb_query(bb, _STATICS):
                chars.append("#")
            elif space.bb_query(bb, _BOX):
                chars.append("T")
            elif gx0 <= x + cell / 2 <= gx1 and gy0 <= y + cell / 2 <= gy1:
                chars.append("=")
            else:
                chars.append(".")
        lines.append("".join(chars))
    arrows = "  ".join(
        f"{i + 1}:{h:.0f}deg{' holds' if g else ''}"
        for i, ((_, _, h), g) in enumerate(zip(poses, held, strict=True))
    )
    lines.append(f"step {step}  {arrows}")
    return "\n".join(lines) + "\n"
