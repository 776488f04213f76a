"""The PettingZoo modules of the Khepera arena: PettingZoo's own conformance tests, and the
arena's behaviour through them."""

from __future__ import annotations

import types

import gymnasium
import numpy as np
import pytest
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
    seed_test,
    state_test,
)

from world.arena import FORWARD, GRASP_REWARD, ROBOT_RADIUS, STAND, ArenaLayout
from world.pettingzoo import khepera_arena

from test_pettingzoo import module_with, strict_warnings


def _module(**kwargs) -> types.SimpleNamespace:
    return module_with(khepera_arena, **kwargs)


@strict_warnings
@pytest.mark.parametrize("options", [{}, {"observation": "local"}, {"starts": "tests"},
                                     {"n_agents": 3, "sensor_noise": 30.0}])  # fmt: skip
def test_pettingzoo_api(options):
    env = khepera_arena.parallel_env(**options)
    parallel_api_test(env, num_cycles=300)
    assert env.max_cycles == 300
    aec = khepera_arena.env(**options)
    assert isinstance(aec, AECEnv)
    api_test(aec, num_cycles=300)


@strict_warnings
@pytest.mark.parametrize("options", [{}, {"observation": "local", "sensor_noise": 30.0,
                                          "bearing_noise": 10.0}])  # fmt: skip
def test_pettingzoo_seed_tests(options):
    mod = _module(**options)
    parallel_seed_test(mod.parallel_env, num_cycles=200)
    seed_test(mod.env, num_cycles=200)


@strict_warnings
@pytest.mark.parametrize("options", [{}, {"starts": "test1"}, {"n_agents": 4}])
def test_pettingzoo_max_cycles(options):
    max_cycles_test(_module(**options) if options else khepera_arena)


@strict_warnings
def test_pettingzoo_state_and_render_tests():
    state_test(khepera_arena.env(), khepera_arena.parallel_env(), num_cycles=50)
    render_test(khepera_arena.env)


def test_spaces_and_state():
    env = khepera_arena.parallel_env(observation="local")
    assert isinstance(env, ParallelEnv)
    assert env.metadata["name"] == "wolfpack_khepera_arena_v0"
    space = env.observation_space("agent_0")
    assert isinstance(space, gymnasium.spaces.MultiDiscrete)
    assert space.nvec.tolist() == [3, 3, 3, 3, 3, 9, 9, 2, 2]
    assert env.state_space.nvec.tolist() == [3, 3, 3, 3, 3, 9, 9, 2] * 2
    assert env.action_space("agent_1") == gymnasium.spaces.Discrete(4)
    obs, infos = env.reset(seed=1)
    assert env.state().tolist()[:8] == obs["agent_0"].tolist()[:8]
    assert env.state().tolist()[8:] == obs["agent_1"].tolist()[:8]
    assert infos == {"agent_0": {}, "agent_1": {}}


def test_a_grasp_through_the_parallel_api_and_the_outcome_in_infos():
    lay = ArenaLayout(name="open", target=(700.0, 1100.0, 1000.0, 1200.0),
                      goal=(600.0, 1200.0, 1400.0, 1800.0), width=1800.0, height=1800.0,
                      starts={"below": ((800.0, 1000.0 - ROBOT_RADIUS - 10.0, 90.0),
                                        (1000.0, 1000.0 - ROBOT_RADIUS - 10.0, 90.0))})  # fmt: skip
    env = khepera_arena.parallel_env(layout=lay, starts="below", render_mode="ansi")
    env.reset()
    assert "1" in env.render() and "T" in env.render()
    obs, rewards, _, _, infos = env.step({"agent_0": np.int64(FORWARD), "agent_1": STAND})
    assert rewards == {"agent_0": GRASP_REWARD, "agent_1": 0.0}
    assert obs["agent_0"][7] == 1 and infos["agent_0"] == {"outcome": None}
    while env.agents:
        obs, rewards, terms, _, infos = env.step({"agent_0": FORWARD, "agent_1": FORWARD})
    assert infos["agent_0"] == {"outcome": "delivered"} and terms == {
        "agent_0": True,
        "agent_1": True,
    }
    with pytest.raises(ValueError, match=r"0\.\.3"):
        env.reset()
        env.step({"agent_0": 4, "agent_1": STAND})
