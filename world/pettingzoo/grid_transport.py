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

import operator
from pathlib import Path
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from world.grid import N_ACTIONS, GridTransport, Layout, load_layout
from world.spaces import MultiDiscrete

__all__ = ["GridTransportParallelEnv", "env", "parallel_env"]


def env(**kwargs: Any) -> AECEnv:
    """The task as a PettingZoo AEC environment; arguments as for :func:`parallel_env`."""
    aec = parallel_to_aec(parallel_env(**kwargs))
    aec = wrappers.AssertOutOfBoundsWrapper(aec)
    return wrappers.OrderEnforcingWrapper(aec)


def parallel_env(**kwargs: Any) -> GridTransportParallelEnv:
    """The task as a PettingZoo parallel environment (see :class:`GridTransportParallelEnv`)."""
    return GridTransportParallelEnv(**kwargs)


def _gym_space(space: MultiDiscrete) -> spaces.MultiDiscrete:
    """Our inclusive-bounds space as the equivalent gymnasium space."""
    return spaces.MultiDiscrete(
        np.array(space.nvec, dtype=np.int64),
        dtype=np.int64,
        start=np.array(space.low, dtype=np.int64),
    )


class GridTransportParallelEnv(ParallelEnv[str, np.ndarray, int]):
    """The grid transport task with PettingZoo's parallel API.

    Args:
        layout: a built-in layout name (``"paper"``), a path to a layout TOML file, or a
            :class:`world.grid.Layout`.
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
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        if not isinstance(layout, Layout):
            layout = load_layout(layout)
        self._grid = GridTransport(layout, n_agents=n_agents, max_steps=max_cycles)
        self.layout = layout
        self.render_mode = render_mode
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

        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        # One space object per agent, created once: PettingZoo requires observation_space(a)
        # to return the same object every time, and separate objects seed independently.
        self.observation_spaces = {
            a: _gym_space(self._grid.observation_space) for a in self.possible_agents
        }
        self.action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        self.state_space = _gym_space(self._grid.observation_space)
        self._rng: np.random.Generator | None = None
        self._joint: tuple[int, ...] | None = None  # last joint observation; None before reset

    # -- spaces -----------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.MultiDiscrete:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    @property
    def max_cycles(self) -> int:
        return self._grid.max_steps

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        # PettingZoo's parallel_api_test assigns this attribute to set the episode length.
        if value < 1:
            raise ValueError(f"max_cycles must be >= 1, got {value}")
        self._grid.max_steps = int(value)

    # -- episode ----------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start an episode. ``seed`` reseeds the generator used by ``random_starts``;
        ``options`` is accepted for API compatibility and ignored."""
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(seed)
        starts = self._draw_starts() if self.random_starts else None
        self._joint = self._grid.reset(starts)
        self.agents = self.possible_agents[:]
        if self.render_mode == "human":
            self.render()
        return self._observations(), {a: {} for a in self.agents}

    def step(
        self, actions: dict[str, int]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict],
    ]:
        """Apply one joint action; ``actions`` needs an integer action for every live agent."""
        if not self.agents:
            raise RuntimeError("step() called with no live agents; call reset() first")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(f"actions given for agents that are not live: {sorted(unknown)}")
        joint_action = [_checked_action(agent, actions) for agent in self.agents]

        result = self._grid.step(joint_action)
        self._joint = result.observation
        agents = self.agents
        observations = self._observations()
        rewards = dict(zip(agents, result.rewards, strict=True))
        terminations = dict.fromkeys(agents, result.terminated)
        truncations = dict.fromkeys(agents, result.truncated)
        infos: dict[str, dict] = {a: {} for a in agents}
        if result.terminated or result.truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The joint observation ``[x1, y1, g1, ...]`` (an element of ``state_space``)."""
        if self._joint is None:
            raise RuntimeError("state() called before reset()")
        return np.array(self._joint, dtype=np.int64)

    def render(self) -> str | None:
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; create the environment with "
                "render_mode='ansi' or 'human'"
            )
            return None
        text = self._grid.render_ansi()
        if self.render_mode == "human":
            print(text, end="")
            return None
        return text

    def close(self) -> None:
        """Nothing to release: the environment holds no windows, files or processes."""

    # -- helpers ----------------------------------------------------------------------------
    def _draw_starts(self) -> list[tuple[int, int]]:
        assert self._rng is not None
        n = len(self.possible_agents)
        picks = self._rng.choice(len(self._bottom_cells), size=n, replace=False)
        return [self._bottom_cells[i] for i in picks]

    def _observations(self) -> dict[str, np.ndarray]:
        # A separate array per agent, so that one learner changing its copy affects no other.
        return {a: np.array(self._joint, dtype=np.int64) for a in self.agents}


def _checked_action(agent: str, actions: dict[str, Any]) -> int:
    """The agent's action as a plain int (numpy integers accepted), validated."""
    if agent not in actions:
        raise ValueError(f"no action given for live agent {agent!r}")
    action = actions[agent]
    try:
        value = int(operator.index(action))
    except TypeError:
        raise TypeError(f"action for {agent!r} must be an integer, got {action!r}") from None
    if not 0 <= value < N_ACTIONS:
        raise ValueError(f"action for {agent!r} must be in 0..{N_ACTIONS - 1}, got {value}")
    return value
