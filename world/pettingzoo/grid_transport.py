"""PettingZoo modules for the cooperative grid transport task (paper section 4.1).

``n_agents`` robots (``agent_0``, ``agent_1``, ...) move on a grid whose obstacles they are
never shown.  Each must step into one side of a target to grasp it (reward 1 for that agent),
and once every agent holds it the group carries it to the home row (the top row) by choosing
the same move together (reward 10 for every agent; the episode terminates).  Episodes are
truncated after ``max_cycles`` steps.  The rules are exactly those of
:class:`world.grid.GridTransport`; see that module for the details.

* Observation (the same for every agent): the joint vector ``[x1, y1, g1, x2, y2, g2, ...]``
  of every agent's cell and grasp (0 free, 1 left, 2 right, 3 below, 4 above), as an int64
  array in a ``gymnasium.spaces.MultiDiscrete`` space.  ``state()`` returns the same vector.
* Action: ``Discrete(5)``, 0 left, 1 right, 2 down, 3 up, 4 stand.  Moves are simultaneous.
* ``random_starts=True`` puts the agents on random distinct free cells of the bottom row at
  each reset, drawn from a generator seeded by ``reset(seed=...)``; otherwise they start on
  the layout's start cells and the environment has no randomness at all.

Example (parallel API; ``env(...)`` takes the same arguments and gives the AEC version)::

    from world.pettingzoo import grid_transport

    env = grid_transport.parallel_env(layout="paper", n_agents=2, random_starts=True)
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
    env.close()
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from world.grid import GridTransport, load_layout
from world.grid_types import Layout
from world.pettingzoo._world_env import WorldParallelEnv, entry_points

__all__ = ["GridTransportParallelEnv", "env", "parallel_env"]


class GridTransportParallelEnv(WorldParallelEnv):
    """The grid transport task with PettingZoo's parallel API.

    Args:
        layout: a built-in layout name (``"paper"``), a path to a layout TOML file, or a
            :class:`world.grid_types.Layout`.
        n_agents: number of robots, 1..4 (the layout must have that many start cells).
        max_cycles: steps after which an episode is truncated.
        render_mode: ``None``, ``"ansi"`` (``render()`` returns the grid as text) or
            ``"human"`` (the text is printed after every reset and step, and on ``render()``).
        random_starts: start each episode on random distinct free bottom-row cells.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "wolfpack_grid_transport_v0",
        "render_modes": ["ansi", "human"],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        layout: str | Path | Layout = "paper",
        n_agents: int = 2,
        max_cycles: int = 500,
        render_mode: str | None = None,
        random_starts: bool = False,
    ) -> None:
        if not isinstance(layout, Layout):
            layout = load_layout(layout)
        self._grid = GridTransport(layout, n_agents=n_agents, max_steps=max_cycles)
        self.layout = layout
        self.random_starts = random_starts
        self._bottom_cells = [
            (x, 1)
            for x in range(1, layout.width + 1)
            if (x, 1) not in layout.obstacles and (x, 1) != layout.target
        ]
        if random_starts and len(self._bottom_cells) < n_agents:
            raise ValueError(
                f"layout {layout.name!r} has {len(self._bottom_cells)} free bottom-row cells, "
                f"random_starts needs {n_agents}"
            )
        super().__init__(self._grid, render_mode)

    def _start(self) -> list[tuple[int, int]] | None:
        if not self.random_starts:
            return None
        assert self._rng is not None
        n = len(self.possible_agents)
        picks = self._rng.choice(len(self._bottom_cells), size=n, replace=False)
        return [self._bottom_cells[i] for i in picks]

    def _text(self) -> str:
        return self._grid.render_ansi()


env, parallel_env = entry_points(GridTransportParallelEnv)
