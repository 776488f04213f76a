"""PettingZoo modules for the Khepera arena (paper section 4.2): robots in a room they are
never shown find a box, grasp it together and push it into the goal region.

``n_agents`` robots (``agent_0``, ``agent_1``, ...) drive with four actions: 0 forward 50 mm,
1 turn 25 degrees clockwise, 2 counter-clockwise, 3 stand.  A robot touching the box grasps it
(reward 1) and waits for its teammates; once every robot holds, they move it together, and
the box's centre inside the goal region gives every robot 10 and terminates the episode.  A
robot touching a wall, an obstacle or another robot (or the carried box touching a wall or an
obstacle) also terminates it, with no reward.  Episodes are truncated after ``max_cycles``
steps.  The rules are exactly those of :class:`world.arena.Arena`; see that module for the
physics, the sensors and the bins.

* Observation: with ``observation="joint"`` (the paper's eq. 25) every agent observes the
  joint vector of every robot's [l1..l5, d, p, g] (16 values for two robots); with
  ``"local"`` a robot observes its own 8 values and its teammates' grasp flags.  int64 arrays
  in ``gymnasium.spaces.MultiDiscrete`` spaces.  ``state()`` is the joint vector.
* Action: ``Discrete(4)``.  Moves are simultaneous.
* Starts: ``starts="random"`` draws free poses from a generator seeded by ``reset(seed=...)``
  (as is the sensor noise, ``sensor_noise`` mm and ``bearing_noise`` degrees); ``"tests"``
  cycles through the paper's three tests (Table 2), ``"test1"`` etc. is one of them.
* ``render_mode="ansi"``: ``render()`` returns the room as text, 100 mm a character;
  ``"human"`` prints it after every reset and step.

Example (the AEC API, one agent at a time; ``parallel_env(...)`` takes the same arguments and
gives the parallel version, as in :mod:`world.pettingzoo.grid_transport`)::

    from world.pettingzoo import khepera_arena

    env = khepera_arena.env(observation="local", starts="tests", render_mode="ansi")
    env.reset(seed=0)
    for agent in env.agent_iter():
        observation, reward, termination, truncation, info = env.last()
        env.step(None if termination or truncation else env.action_space(agent).sample())
    print(env.render())
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from world.arena import Arena, ArenaLayout, load_arena
from world.pettingzoo._world_env import WorldParallelEnv, entry_points

__all__ = ["KheperaArenaParallelEnv", "env", "parallel_env"]


class KheperaArenaParallelEnv(WorldParallelEnv):
    """The Khepera arena with PettingZoo's parallel API.

    Args:
        layout: a built-in arena name (``"paper"``), a path to an arena TOML file, or a
            :class:`world.arena.ArenaLayout`.
        n_agents: number of robots, 1..8 (the paper's tests are for two).
        max_cycles: steps after which an episode is truncated (the paper: 2,000).
        observation: ``"joint"`` or ``"local"``.
        starts: ``"random"``, ``"tests"``, ``"test1"``, ``"test2"`` or ``"test3"``.
        sensor_noise, bearing_noise: standard deviations (mm, degrees) of the readings.
        render_mode: ``None``, ``"ansi"`` or ``"human"``.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "wolfpack_khepera_arena_v0",
        "render_modes": ["ansi", "human"],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        layout: str | Path | ArenaLayout = "paper",
        n_agents: int = 2,
        max_cycles: int = 2000,
        observation: str = "joint",
        starts: str = "random",
        sensor_noise: float = 0.0,
        bearing_noise: float = 0.0,
        render_mode: str | None = None,
    ) -> None:
        if not isinstance(layout, ArenaLayout):
            layout = load_arena(layout)
        self.layout = layout
        self._arena = Arena(
            layout,
            n_agents,
            max_cycles,
            observation=observation,
            starts=starts,
            sensor_noise=sensor_noise,
            bearing_noise=bearing_noise,
        )
        super().__init__(self._arena, render_mode)

    def _info(self) -> dict:
        return {"outcome": self._arena.outcome}

    def _text(self) -> str:
        return self._arena.render_ansi()


env, parallel_env = entry_points(KheperaArenaParallelEnv)
