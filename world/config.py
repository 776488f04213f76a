"""What a spec's ``[world]`` table says, and how to build that world.

``kind`` chooses the world (:class:`world.base.World`); the other keys either apply to every
kind (``layout``, ``agents``, ``max_steps``) or to one kind only, and setting a key of another
kind is an error, so a spec never carries a setting that does nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from world.base import World
from world.grid import MAX_AGENTS, GridTransport, load_layout, random_layout

KINDS = ("grid",)
# Keys that only one kind reads, and each kind's defaults for the shared ones.
_ONLY = {
    "obstacles": "grid",
    "layout_seed": "grid",
}
_DEFAULTS = {
    "grid": {"max_steps": 500, "obstacles": 6},
}
_MAX_AGENTS = {"grid": MAX_AGENTS}


@dataclass(frozen=True)
class WorldConfig:
    """``kind = "grid"``: the transport task of section 4.1.

    ``layout`` is a built-in name (``paper``), a path to a layout TOML file, or (grid)
    ``random``: a solvable random layout of ``obstacles`` obstacles drawn from
    ``layout_seed``, or from the run seed if unset.  ``max_steps`` defaults to 500.
    """

    kind: str = "grid"
    layout: str = "paper"
    agents: int = 2
    max_steps: int | None = None
    obstacles: int | None = None
    layout_seed: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"world kind {self.kind!r} is not known (known: {KINDS})")
        for f in fields(self):
            owner = _ONLY.get(f.name)
            if owner is not None and owner != self.kind and getattr(self, f.name) is not None:
                raise ValueError(
                    f"world.{f.name} applies to kind {owner!r} only, not {self.kind!r}"
                )
        for key, value in _DEFAULTS[self.kind].items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
        top = _MAX_AGENTS[self.kind]
        if not 1 <= self.agents <= top:
            raise ValueError(f"world.agents must be in 1..{top}, got {self.agents}")
        if self.max_steps < 1:
            raise ValueError(f"world.max_steps must be >= 1, got {self.max_steps}")
        if self.obstacles is not None and self.obstacles < 0:
            raise ValueError(f"world.obstacles must be >= 0, got {self.obstacles}")

    def build(self, seed: int) -> World:
        """The world this config describes, its randomness (if any) drawn from ``seed``."""
        if self.layout == "random":
            s = self.layout_seed if self.layout_seed is not None else seed
            layout = random_layout(s, n_agents=self.agents, n_obstacles=self.obstacles)
        else:
            layout = load_layout(self.layout)
        return GridTransport(layout, self.agents, self.max_steps)
