"""A PettingZoo parallel environment around any :class:`world.base.World`.

The world modules (``grid_transport``, ``khepera_arena``) subclass it with their own
arguments, metadata, starts and rendering, and get their module-level ``env`` and
``parallel_env`` from :func:`entry_points`; the API (spaces as persistent per-agent objects,
seeding, validation of actions, ``state()``, ``max_cycles``) lives here once.
"""

from __future__ import annotations

import json
import operator
from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from world.base import Observation, Start, World
from world.spaces import MultiDiscrete


def aec_env(parallel: ParallelEnv) -> AECEnv:
    """The AEC version of a parallel environment, with PettingZoo's standard wrappers."""
    aec = parallel_to_aec(parallel)
    aec = wrappers.AssertOutOfBoundsWrapper(aec)
    return wrappers.OrderEnforcingWrapper(aec)


def entry_points(
    cls: type[WorldParallelEnv],
) -> tuple[Callable[..., AECEnv], Callable[..., WorldParallelEnv]]:
    """A PettingZoo module's two constructors for ``cls``: ``env(**kwargs)``, the task as an
    AEC environment (:func:`aec_env`), and ``parallel_env(**kwargs)``, as a parallel one;
    both take ``cls``'s arguments."""

    def env(**kwargs: Any) -> AECEnv:
        return aec_env(cls(**kwargs))

    def parallel_env(**kwargs: Any) -> WorldParallelEnv:
        return cls(**kwargs)

    name = cls.__name__
    env.__doc__ = f"The task as a PettingZoo AEC environment; arguments as for :class:`{name}`."
    parallel_env.__doc__ = f"The task as a PettingZoo parallel environment (:class:`{name}`)."
    return env, parallel_env


def gym_space(space: MultiDiscrete) -> spaces.MultiDiscrete:
    """Our inclusive-bounds space as the equivalent gymnasium space."""
    return spaces.MultiDiscrete(
        np.array(space.nvec, dtype=np.int64),
        dtype=np.int64,
        start=np.array(space.low, dtype=np.int64),
    )


class WorldParallelEnv(ParallelEnv[str, np.ndarray, int]):
    """``world`` with PettingZoo's parallel API; agents are ``agent_0 .. agent_{n-1}``.

    Subclasses set ``metadata`` and may override :meth:`_start` (where an episode starts)
    and :meth:`_text` (what ``render()`` shows).
    """

    metadata: dict[str, Any]

    def __init__(self, world: World, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.world = world
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(world.n_agents)]
        self.agents: list[str] = []
        # One space object per agent, created once: PettingZoo requires observation_space(a)
        # to return the same object every time, and separate objects seed independently.
        self.observation_spaces = {
            a: gym_space(world.observation_space) for a in self.possible_agents
        }
        self.action_spaces = {a: spaces.Discrete(world.n_actions) for a in self.possible_agents}
        self.state_space = gym_space(world.state_space)
        self._rng: np.random.Generator | None = None
        self._joint: Observation | None = None  # last joint observation; None before reset
        self._obs: tuple[Observation, ...] = ()

    # -- spaces -----------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.MultiDiscrete:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    @property
    def max_cycles(self) -> int:
        return self.world.max_steps

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        # PettingZoo's parallel_api_test assigns this attribute to set the episode length.
        if value < 1:
            raise ValueError(f"max_cycles must be >= 1, got {value}")
        self.world.max_steps = int(value)

    # -- episode ----------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start an episode. ``seed`` reseeds the environment's generators (random starts,
        sensor noise); ``options`` is accepted for API compatibility and ignored."""
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(seed)
            self.world.seed(seed)
        self._joint = self.world.reset(self._start())
        self._obs = self.world.observations()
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
        n = self.world.n_actions
        joint_action = [_checked_action(agent, actions, n) for agent in self.agents]

        result = self.world.step(joint_action)
        self._joint = result.observation
        self._obs = result.observations
        agents = self.agents
        observations = self._observations()
        rewards = dict(zip(agents, result.rewards, strict=True))
        terminations = dict.fromkeys(agents, result.terminated)
        truncations = dict.fromkeys(agents, result.truncated)
        infos: dict[str, dict] = {a: self._info() for a in agents}
        if result.terminated or result.truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The joint observation (an element of ``state_space``)."""
        if self._joint is None:
            raise RuntimeError("state() called before reset()")
        return np.array(self._joint, dtype=np.int64)

    def render(self) -> str | None:
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; create the environment with "
                f"render_mode set to one of {self.metadata['render_modes']}"
            )
            return None
        text = self._text()
        if self.render_mode == "human":
            print(text, end="")
            return None
        return text

    def close(self) -> None:
        """Nothing to release: the environment holds no windows, files or processes."""

    # -- hooks ------------------------------------------------------------------------------
    def _start(self) -> Start | None:
        """Where the next episode starts (None: the world's own choice)."""
        return None

    def _info(self) -> dict:
        """Each agent's info dict after a step."""
        return {}

    def _text(self) -> str:
        """What ``render()`` shows: by default the world's frame as one JSON line."""
        return json.dumps(self.world.frame()) + "\n"

    # -- helpers ----------------------------------------------------------------------------
    def _observations(self) -> dict[str, np.ndarray]:
        # A separate array per agent, so that one learner changing its copy affects no other.
        return {a: np.array(o, dtype=np.int64) for a, o in zip(self.agents, self._obs, strict=True)}


def _checked_action(agent: str, actions: dict[str, Any], n_actions: int) -> int:
    """The agent's action as a plain int (numpy integers accepted), validated."""
    if agent not in actions:
        raise ValueError(f"no action given for live agent {agent!r}")
    action = actions[agent]
    try:
        value = int(operator.index(action))
    except TypeError:
        raise TypeError(f"action for {agent!r} must be an integer, got {action!r}") from None
    if not 0 <= value < n_actions:
        raise ValueError(f"action for {agent!r} must be in 0..{n_actions - 1}, got {value}")
    return value
