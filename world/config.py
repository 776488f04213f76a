"""What a spec's ``[world]`` table says, and how to build that world."""

from __future__ import annotations

from dataclasses import dataclass

from world.grid import MAX_AGENTS, GridTransport, load_layout, random_layout


@dataclass(frozen=True)
class WorldConfig:
    """``kind = "grid"``: the transport task of section 4.1.

    ``layout`` is a built-in name (``paper``), a path to a layout TOML file, or ``random`` (a
    solvable random layout drawn from ``layout_seed``, or from the run seed if unset).
    """

    kind: str = "grid"
    layout: str = "paper"
    agents: int = 2
    max_steps: int = 500
    obstacles: int = 6
    layout_seed: int | None = None

    def __post_init__(self) -> None:
        if self.kind != "grid":
            raise ValueError(f"world kind {self.kind!r} is not known (known: 'grid')")
        if not 1 <= self.agents <= MAX_AGENTS:
            raise ValueError(f"world.agents must be in 1..{MAX_AGENTS}, got {self.agents}")
        if self.max_steps < 1:
            raise ValueError(f"world.max_steps must be >= 1, got {self.max_steps}")
        if self.obstacles < 0:
            raise ValueError(f"world.obstacles must be >= 0, got {self.obstacles}")

    def build(self, seed: int) -> GridTransport:
        """The environment this config describes; ``seed`` only matters for random layouts."""
        if self.layout == "random":
            s = self.layout_seed if self.layout_seed is not None else seed
            layout = random_layout(s, n_agents=self.agents, n_obstacles=self.obstacles)
        else:
            layout = load_layout(self.layout)
        return GridTransport(layout, self.agents, self.max_steps)
