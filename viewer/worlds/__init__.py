"""How each kind of world is drawn in Rerun, in one place, keyed by the world kind that
``world/info`` and ``world/history`` announce (``grid`` and ``arena``).

A drawing is built from the world's ``scene`` (what never changes: for the grid its layout),
the run's agent ids and observation space.  It logs the static map once, each batch of
``state`` messages (agents, target, grasp, each agent's path in the current episode,
rewards) and, for every snapshot, an agent's value map; it also names the views that show
them.  Everything here is plain Rerun calls on a given recording: no bus.

The grid's drawing is in :mod:`viewer.worlds.grid` (with the entities it logs), the arena's
in :mod:`viewer.worlds.arena`, what they share in :mod:`viewer.worlds.common`.
"""

from __future__ import annotations

from collections.abc import Sequence

from viewer.worlds.arena import ArenaDrawing
from viewer.worlds.grid import GridDrawing
from world.spaces import MultiDiscrete

DRAWINGS: dict[str, type] = {"grid": GridDrawing, "arena": ArenaDrawing}
"""World kind -> drawing class.  A new world registers its drawing here."""


def drawing_for(kind: str, scene: dict, agents: Sequence[int], space: MultiDiscrete):
    """The drawing of a world kind; ValueError naming the known kinds for any other."""
    cls = DRAWINGS.get(kind)
    if cls is None:
        raise ValueError(f"no drawing for world kind {kind!r}; known: {sorted(DRAWINGS)}")
    return cls(scene, agents, space)
