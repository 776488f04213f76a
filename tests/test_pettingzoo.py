"""The PettingZoo modules of the grid transport task: PettingZoo's own conformance tests, and
concrete behaviour on the paper layout."""

from __future__ import annotations

import functools
import types
from importlib import resources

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

from world.grid import DELIVERY_REWARD, GRASP_REWARD, load_layout, optimal_steps
from world.grid_types import LEFT, RIGHT, STAND, UP
from world.pettingzoo import grid_transport

AGENT_COUNTS = [2, 3, 4]

# An optimal episode on the paper layout with two agents (section 4.1).  agent_0 starts at
# (2, 1), climbs the left column and grasps the target at (4, 4) from the left at step 5;
# agent_1 starts at (7, 1), goes round the obstacle at (7, 4) and grasps from the right at
# step 6.  The group then lifts the target to row 5, slides right twice past the wall at
# y = 6 and climbs into the home row: delivery at step 11.
SCRIPT = [
    (UP, LEFT),
    (UP, UP),
    (UP, UP),
    (RIGHT, UP),
    (RIGHT, LEFT),  # agent_0 grasps
    (STAND, LEFT),  # agent_1 grasps
    (UP, UP),
    (RIGHT, RIGHT),
    (RIGHT, RIGHT),
    (UP, UP),
    (UP, UP),  # delivered
]


# PettingZoo's tests report most problems only as warnings; make every warning an error except
# the advice to prefer Box/Discrete spaces (the observation is deliberately MultiDiscrete).
strict_warnings = pytest.mark.filterwarnings(
    "error", r"ignore:(Observation|State) space .* probably should be:UserWarning"
)


def module_with(module, **kwargs) -> types.SimpleNamespace:
    """A module-like object whose env/parallel_env are ``module``'s with some arguments
    fixed (test_pettingzoo_arena.py uses it too)."""
    return types.SimpleNamespace(
        env=functools.partial(module.env, **kwargs),
        parallel_env=functools.partial(module.parallel_env, **kwargs),
    )


def _module(**kwargs) -> types.SimpleNamespace:
    return module_with(grid_transport, **kwargs)


def _cell_rows(text: str) -> list[list[str]]:
    """The grid lines of an ansi render, indexed [height - y][x - 1]."""
    return [line.split() for line in text.splitlines()[:-1]]


# -- PettingZoo's own tests ---------------------------------------------------------------------
@strict_warnings
@pytest.mark.parametrize("random_starts", [False, True])
@pytest.mark.parametrize("n_agents", AGENT_COUNTS)
def test_pettingzoo_parallel_api(n_agents, random_starts):
    env = grid_transport.parallel_env(n_agents=n_agents, random_starts=random_starts)
    parallel_api_test(env, num_cycles=600)
    # parallel_api_test sets env.max_cycles; it must have reached the underlying episode length.
    assert env.max_cycles == 600


@strict_warnings
@pytest.mark.parametrize("random_starts", [False, True])
@pytest.mark.parametrize("n_agents", AGENT_COUNTS)
def test_pettingzoo_aec_api(n_agents, random_starts):
    env = grid_transport.env(n_agents=n_agents, random_starts=random_starts)
    assert isinstance(env, AECEnv)
    api_test(env, num_cycles=600)


@strict_warnings
@pytest.mark.parametrize("n_agents", AGENT_COUNTS)
def test_pettingzoo_seed_tests(n_agents):
    mod = _module(n_agents=n_agents, random_starts=True)
    parallel_seed_test(mod.parallel_env, num_cycles=200)
    seed_test(mod.env, num_cycles=200)


@strict_warnings
@pytest.mark.parametrize("n_agents", AGENT_COUNTS)
def test_pettingzoo_max_cycles(n_agents):
    if n_agents == 2:
        max_cycles_test(grid_transport)
    else:
        max_cycles_test(_module(n_agents=n_agents))


@strict_warnings
def test_pettingzoo_state_and_render_tests():
    state_test(grid_transport.env(), grid_transport.parallel_env(), num_cycles=50)
    render_test(grid_transport.env)


# -- spaces, observations, state --------------------------------------------------------------
@pytest.mark.parametrize(("n_agents", "sides"), [(2, 2), (3, 3), (4, 4)])
def test_spaces(n_agents, sides):
    env = grid_transport.parallel_env(n_agents=n_agents)
    agents = [f"agent_{i}" for i in range(n_agents)]
    assert env.possible_agents == agents
    assert isinstance(env, ParallelEnv)
    assert env.metadata["name"] == "wolfpack_grid_transport_v0"
    for agent in agents:
        space = env.observation_space(agent)
        assert isinstance(space, gymnasium.spaces.MultiDiscrete)
        assert space is env.observation_space(agent)
        assert space.nvec.tolist() == [8, 7, sides + 1] * n_agents
        assert space.start.tolist() == [1, 1, 0] * n_agents
        assert env.action_space(agent) == gymnasium.spaces.Discrete(5)
        assert env.action_space(agent) is env.action_space(agent)
    # separate objects per agent, so that seeding one space leaves the others alone
    assert env.observation_space("agent_0") is not env.observation_space("agent_1")
    assert env.action_space("agent_0") is not env.action_space("agent_1")
    assert env.state_space == env.observation_space("agent_0")


def test_reset_observations_are_the_layout_starts():
    env = grid_transport.parallel_env()
    observations, infos = env.reset(seed=123)
    assert env.agents == ["agent_0", "agent_1"]
    assert infos == {"agent_0": {}, "agent_1": {}}
    for agent, obs in observations.items():
        assert obs.dtype == np.int64
        assert obs.tolist() == [2, 1, 0, 7, 1, 0]
        assert env.observation_space(agent).contains(obs)
    assert observations["agent_0"] is not observations["agent_1"]
    assert env.state().tolist() == [2, 1, 0, 7, 1, 0]
    assert env.state_space.contains(env.state())


def test_layout_can_be_a_name_a_path_or_a_layout():
    path = resources.files("world") / "layouts" / "paper.toml"
    for layout in ("paper", str(path), load_layout("paper")):
        env = grid_transport.parallel_env(layout=layout, n_agents=3)
        observations, _ = env.reset()
        assert observations["agent_2"].tolist() == [2, 1, 0, 7, 1, 0, 4, 1, 0]


# -- rendering -------------------------------------------------------------------------------
def test_ansi_render_shows_the_layout():
    env = grid_transport.parallel_env(render_mode="ansi")
    env.reset()
    text = env.render()
    assert isinstance(text, str)
    rows = _cell_rows(text)
    assert len(rows) == 7 and all(len(r) == 8 for r in rows)

    def at(x: int, y: int) -> str:
        return rows[7 - y][x - 1]

    assert at(4, 4) == "T"
    obstacles = {(x, y) for y in range(1, 8) for x in range(1, 9) if at(x, y) == "#"}
    assert obstacles == {(2, 6), (3, 6), (4, 6), (7, 4), (3, 3)}
    assert at(2, 1) == "1" and at(7, 1) == "2"
    assert rows[0] == ["="] * 8  # the home row
    assert text.count("T") == 1


def test_human_render_prints_the_ansi_text(capsys):
    ansi = grid_transport.parallel_env(render_mode="ansi")
    ansi.reset()
    human = grid_transport.parallel_env(render_mode="human")
    human.reset()
    assert capsys.readouterr().out == ansi.render()  # printed on reset
    human.step({"agent_0": UP, "agent_1": UP})
    ansi.step({"agent_0": UP, "agent_1": UP})
    assert capsys.readouterr().out == ansi.render()  # and on step
    assert human.render() is None
    assert capsys.readouterr().out == ansi.render()


def test_bad_render_mode_is_rejected():
    with pytest.raises(ValueError, match="render_mode"):
        grid_transport.parallel_env(render_mode="rgb_array")


# -- episodes ----------------------------------------------------------------------------------
def test_script_is_optimal():
    assert optimal_steps(load_layout("paper"), 2) == len(SCRIPT) == 11


def test_scripted_delivery_parallel():
    env = grid_transport.parallel_env(render_mode="ansi")
    env.reset()
    totals = {"agent_0": 0.0, "agent_1": 0.0}
    for t, (a0, a1) in enumerate(SCRIPT, start=1):
        assert env.agents == ["agent_0", "agent_1"]
        obs, rewards, terminations, truncations, infos = env.step({"agent_0": a0, "agent_1": a1})
        expected = {
            5: {"agent_0": GRASP_REWARD, "agent_1": 0.0},
            6: {"agent_0": 0.0, "agent_1": GRASP_REWARD},
            11: {"agent_0": DELIVERY_REWARD, "agent_1": DELIVERY_REWARD},
        }.get(t, {"agent_0": 0.0, "agent_1": 0.0})
        assert rewards == expected, f"step {t}"
        assert terminations == {"agent_0": t == 11, "agent_1": t == 11}, f"step {t}"
        assert truncations == {"agent_0": False, "agent_1": False}
        assert set(obs) == set(infos) == {"agent_0", "agent_1"}
        for agent, r in rewards.items():
            totals[agent] += r
        if t == 6:  # both hold: agent_0 on the left (1), agent_1 on the right (2)
            assert obs["agent_0"].tolist() == [3, 4, 1, 5, 4, 2]
    assert totals == {"agent_0": 11.0, "agent_1": 11.0}
    assert env.agents == []
    # delivered: agents and target in the home row, target between its holders at x = 6
    assert obs["agent_0"].tolist() == [5, 7, 1, 7, 7, 2]
    assert _cell_rows(env.render())[0] == ["=", "=", "=", "=", "1", "T", "2", "="]
    with pytest.raises(RuntimeError, match="no live agents"):
        env.step({"agent_0": UP, "agent_1": UP})


def test_scripted_delivery_aec():
    env = grid_transport.env()
    env.reset()
    totals = {"agent_0": 0.0, "agent_1": 0.0}
    finished = {}
    steps = iter(SCRIPT)
    joint: tuple[int, int] = (STAND, STAND)
    for agent in env.agent_iter():
        obs, reward, terminated, truncated, _ = env.last()
        totals[agent] += reward
        if terminated or truncated:
            finished[agent] = (terminated, truncated, obs.tolist())
            env.step(None)
            continue
        if agent == "agent_0":
            joint = next(steps)
        env.step(np.int64(joint[int(agent[-1])]))  # numpy integers are accepted
    assert next(steps, None) is None
    assert totals == {"agent_0": 11.0, "agent_1": 11.0}
    final = [5, 7, 1, 7, 7, 2]
    assert finished == {"agent_0": (True, False, final), "agent_1": (True, False, final)}
    assert env.agents == []


def test_truncation_at_max_cycles():
    env = grid_transport.parallel_env(max_cycles=7)
    env.reset()
    for t in range(1, 8):
        obs, rewards, terminations, truncations, _ = env.step({"agent_0": STAND, "agent_1": STAND})
        assert rewards == {"agent_0": 0.0, "agent_1": 0.0}
        assert terminations == {"agent_0": False, "agent_1": False}
        assert truncations == {"agent_0": t == 7, "agent_1": t == 7}, f"step {t}"
        assert env.agents == ([] if t == 7 else ["agent_0", "agent_1"])
    assert obs["agent_0"].tolist() == [2, 1, 0, 7, 1, 0]

    # the episode length can be changed between episodes, as parallel_api_test does
    env.max_cycles = 2
    env.reset()
    env.step({"agent_0": UP, "agent_1": UP})
    _, _, _, truncations, _ = env.step({"agent_0": UP, "agent_1": UP})
    assert truncations == {"agent_0": True, "agent_1": True}
    assert env.agents == []
    with pytest.raises(ValueError, match="max_cycles"):
        env.max_cycles = 0


def test_truncation_aec():
    env = grid_transport.env(max_cycles=3)
    env.reset()
    turns = []
    for agent in env.agent_iter():
        _, _, terminated, truncated, _ = env.last()
        turns.append((agent, terminated, truncated))
        env.step(None if terminated or truncated else STAND)
    live = [("agent_0", False, False), ("agent_1", False, False)] * 3
    assert turns == [*live, ("agent_0", False, True), ("agent_1", False, True)]


def test_actions_are_validated():
    env = grid_transport.parallel_env()
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"agent_0": UP, "agent_1": UP})
    with pytest.raises(RuntimeError, match="reset"):
        env.state()
    env.reset()
    with pytest.raises(ValueError, match="agent_1"):
        env.step({"agent_0": UP})
    with pytest.raises(ValueError, match="not live"):
        env.step({"agent_0": UP, "agent_1": UP, "agent_7": UP})
    with pytest.raises(ValueError, match=r"0\.\.4"):
        env.step({"agent_0": 5, "agent_1": UP})
    with pytest.raises(TypeError, match="integer"):
        env.step({"agent_0": 1.0, "agent_1": UP})
    # none of the rejected calls moved anyone; numpy integers (also 0-d arrays) are accepted
    assert env.state().tolist() == [2, 1, 0, 7, 1, 0]
    env.step({"agent_0": np.int32(UP), "agent_1": np.array(LEFT)})
    assert env.state().tolist() == [2, 2, 0, 6, 1, 0]


def test_aec_rejects_out_of_bounds_actions():
    env = grid_transport.env()
    env.reset()
    with pytest.raises(AssertionError, match="action space"):
        env.step(5)


# -- random starts -----------------------------------------------------------------------------
def _starts(obs: np.ndarray) -> list[tuple[int, int]]:
    return [(int(obs[i]), int(obs[i + 1])) for i in range(0, len(obs), 3)]


@pytest.mark.parametrize("n_agents", AGENT_COUNTS)
def test_random_starts_are_seeded(n_agents):
    first = grid_transport.parallel_env(n_agents=n_agents, random_starts=True)
    second = grid_transport.parallel_env(n_agents=n_agents, random_starts=True)
    free_bottom = {(x, 1) for x in range(1, 9)}  # the paper layout's bottom row is all free
    seen = set()
    for seed in range(20):
        obs_a, _ = first.reset(seed=seed)
        obs_b, _ = second.reset(seed=seed)
        starts = _starts(obs_a["agent_0"])
        assert starts == _starts(obs_b["agent_0"]), f"seed {seed}"
        assert len(set(starts)) == n_agents
        assert set(starts) <= free_bottom
        assert first.state().tolist() == obs_a["agent_0"].tolist()
        seen.add(tuple(starts))
    assert len(seen) > 10  # the starts really vary with the seed

    # unseeded resets continue the seeded stream, identically in both environments
    first.reset(seed=7)
    second.reset(seed=7)
    for _ in range(5):
        assert first.reset()[0]["agent_0"].tolist() == second.reset()[0]["agent_0"].tolist()


def test_random_starts_episodes_are_reproducible():
    runs = []
    for _ in range(2):
        env = grid_transport.parallel_env(n_agents=3, random_starts=True, max_cycles=150)
        obs, _ = env.reset(seed=2024)
        for i, agent in enumerate(env.agents):
            env.action_space(agent).seed(100 + i)
        trace = [obs["agent_0"].tolist()]
        while env.agents:
            actions = {a: env.action_space(a).sample() for a in env.agents}
            obs, rewards, terms, truncs, _ = env.step(actions)
            trace.append((obs["agent_0"].tolist(), rewards, terms, truncs))
        runs.append(trace)
    assert runs[0] == runs[1]
    assert len(runs[0]) >= 2


def test_fixed_starts_ignore_the_seed():
    env = grid_transport.parallel_env(n_agents=4)
    for seed in (0, 1, None):
        obs, _ = env.reset(seed=seed)
        assert _starts(obs["agent_3"]) == [(2, 1), (7, 1), (4, 1), (5, 1)]
