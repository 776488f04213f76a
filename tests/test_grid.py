"""The rules of the grid transport task (section 4.1), one rule a test."""

import pytest

from world.grid import (
    DELIVERY_REWARD,
    GRASP_REWARD,
    GridTransport,
    load_layout,
    optimal_steps,
    random_layout,
)
from world.grid_types import (
    DOWN,
    FREE,
    HOLD_ABOVE,
    HOLD_BELOW,
    HOLD_LEFT,
    HOLD_RIGHT,
    LEFT,
    RIGHT,
    STAND,
    UP,
    GridState,
    Layout,
)

OPEN = Layout(
    name="open",
    target=(4, 4),
    obstacles=frozenset({(6, 2)}),
    starts=((1, 1), (8, 1), (4, 1), (5, 1)),
)


def env_at(cells, grasps=None, n=None, target=(4, 4), layout=OPEN, max_steps=100):
    n = n or len(cells)
    env = GridTransport(layout, n, max_steps=max_steps)
    env.reset()
    env.set_state(GridState(tuple(cells), tuple(grasps or (FREE,) * n), target))
    return env


def cells(env):
    return env.state().cells


def test_paper_layout_reset_observation_and_space():
    env = GridTransport(load_layout("paper"), 2)
    assert env.reset() == (2, 1, 0, 7, 1, 0)
    # The paper writes |S| = (8*7*3)^2 = 112,896; the product is in fact 168^2 = 28,224.
    assert env.observation_space.size == (8 * 7 * 3) ** 2 == 28_224
    assert env.n_actions == 5


def test_state_index_is_a_bijection_on_samples():
    space = GridTransport(OPEN, 2).observation_space
    seen = set()
    for x1 in range(1, 9):
        for y1 in (1, 4, 7):
            for g in (0, 1, 2):
                obs = (x1, y1, g, 9 - x1, 8 - y1, 2 - g)
                i = space.index(obs)
                assert 0 <= i < space.size
                assert space.unindex(i) == obs
                seen.add(i)
    assert len(seen) == 8 * 3 * 3
    assert space.index((1, 1, 0, 1, 1, 0)) == 0
    assert space.index((8, 7, 2, 8, 7, 2)) == space.size - 1
    with pytest.raises(ValueError, match="outside space"):
        space.index((9, 1, 0, 1, 1, 0))


def test_remembered_indices_are_the_computed_ones():
    """``MultiDiscrete.index`` remembers the indices of the first observation tuples it sees
    (a dict lookup every tick instead of the mixed-radix loop): the same numbers for tuples,
    lists and remembered tuples, the same refusal outside the space, and no more than
    ``KNOWN_INDICES`` remembered."""
    from world import spaces

    space = spaces.MultiDiscrete((0, 1), (9, 5))
    fresh = spaces.MultiDiscrete((0, 1), (9, 5))
    for obs in [(a, b) for a in range(10) for b in range(1, 6)] * 2:
        assert space.index(obs) == space.index(list(obs)) == 5 * obs[0] + obs[1] - 1
    assert space == fresh and space._known and not fresh._known  # not part of the value
    for bad in ((10, 1), (0, 0), (0, 1, 2)):
        with pytest.raises(ValueError):
            space.index(bad)
    assert (10, 1) not in space._known
    small = spaces.MultiDiscrete((0,), (99,))
    old, spaces.KNOWN_INDICES = spaces.KNOWN_INDICES, 10
    try:
        assert [small.index((v,)) for v in range(100)] == list(range(100))
    finally:
        spaces.KNOWN_INDICES = old
    assert len(small._known) == 10


def test_four_agents_have_five_grasp_values():
    env = GridTransport(OPEN, 4)
    assert env.observation_space.size == (8 * 7 * 5) ** 4


def test_moves_are_simultaneous():
    env = env_at([(2, 2), (6, 5)])
    env.step([UP, LEFT])
    assert cells(env) == ((2, 3), (5, 5))


def test_walls_and_obstacles_stop_an_agent():
    env = env_at([(1, 1), (5, 2)])
    env.step([LEFT, RIGHT])  # wall; obstacle at (6, 2)
    assert cells(env) == ((1, 1), (5, 2))
    env.step([DOWN, UP])
    assert cells(env) == ((1, 1), (5, 3))


def test_two_agents_entering_one_cell_both_stay():
    env = env_at([(2, 2), (4, 2)])
    env.step([RIGHT, LEFT])
    assert cells(env) == ((2, 2), (4, 2))


def test_moving_into_an_occupied_cell_fails_even_if_it_empties():
    env = env_at([(2, 2), (3, 2)])
    env.step([RIGHT, RIGHT])
    assert cells(env) == ((2, 2), (4, 2))


def test_swapping_places_fails():
    env = env_at([(2, 2), (3, 2)])
    env.step([RIGHT, LEFT])
    assert cells(env) == ((2, 2), (3, 2))


def test_grasping_from_the_left_and_right():
    env = env_at([(3, 4), (5, 4)])
    res = env.step([RIGHT, STAND])
    assert res.observation == (3, 4, HOLD_LEFT, 5, 4, FREE)
    assert res.rewards == (GRASP_REWARD, 0.0)
    res = env.step([STAND, LEFT])
    assert res.observation == (3, 4, HOLD_LEFT, 5, 4, HOLD_RIGHT)
    assert res.rewards == (0.0, GRASP_REWARD)


def test_the_grasp_reward_comes_once_and_a_holder_does_not_move():
    env = env_at([(3, 4), (1, 1)])
    assert env.step([RIGHT, STAND]).rewards == (1.0, 0.0)
    for a in (LEFT, RIGHT, UP, DOWN):
        res = env.step([a, STAND])
        assert res.rewards == (0.0, 0.0)
        assert res.observation[:3] == (3, 4, HOLD_LEFT)


def test_two_agents_cannot_hold_from_below_or_above():
    env = env_at([(4, 3), (4, 5)])
    res = env.step([UP, DOWN])
    assert res.observation == (4, 3, FREE, 4, 5, FREE)
    assert res.rewards == (0.0, 0.0)


def test_three_agents_hold_from_below_four_from_above():
    env = env_at([(4, 3), (3, 4), (5, 4)])
    res = env.step([UP, STAND, STAND])
    assert res.observation[2] == HOLD_BELOW
    env4 = env_at([(4, 5), (3, 4), (5, 4), (4, 3)])
    assert env4.step([DOWN, STAND, STAND, STAND]).observation[2] == HOLD_ABOVE
    env3 = env_at([(4, 5), (3, 4), (5, 4)])
    assert env3.step([DOWN, STAND, STAND]).observation[2] == FREE


def test_the_group_moves_only_on_unanimous_moves_into_free_cells():
    held = (HOLD_LEFT, HOLD_RIGHT)
    env = env_at([(3, 4), (5, 4)], held)
    env.step([UP, LEFT])
    assert env.state().target == (4, 4)
    env.step([STAND, STAND])
    assert env.state().target == (4, 4)
    env.step([UP, UP])
    assert env.state().target == (4, 5)
    assert cells(env) == ((3, 5), (5, 5))
    # an obstacle under the right holder's destination blocks the whole group
    env = env_at([(5, 3), (7, 3)], held, target=(6, 3))
    env.step([DOWN, DOWN])
    assert env.state().target == (6, 3)


def test_delivery_rewards_everyone_and_terminates():
    env = env_at([(3, 6), (5, 6)], (HOLD_LEFT, HOLD_RIGHT), target=(4, 6))
    res = env.step([UP, UP])
    assert res.terminated and not res.truncated
    assert res.rewards == (DELIVERY_REWARD, DELIVERY_REWARD)
    with pytest.raises(RuntimeError, match="reset"):
        env.step([STAND, STAND])


def test_four_agents_deliver_when_the_top_holder_reaches_home():
    grasps = (HOLD_LEFT, HOLD_RIGHT, HOLD_BELOW, HOLD_ABOVE)
    env = env_at([(3, 5), (5, 5), (4, 4), (4, 6)], grasps, target=(4, 5))
    res = env.step([UP] * 4)
    assert res.terminated and res.rewards == (DELIVERY_REWARD,) * 4


def test_truncation_at_max_steps():
    env = GridTransport(OPEN, 2, max_steps=3)
    env.reset()
    results = [env.step([STAND, STAND]) for _ in range(3)]
    assert [r.truncated for r in results] == [False, False, True]
    assert not any(r.terminated for r in results)


@pytest.mark.parametrize("bad", [[5, 0], [-1, 0], [0], [0, 0, 0], [1.0, 0]])
def test_bad_actions_are_rejected(bad):
    env = GridTransport(OPEN, 2)
    env.reset()
    with pytest.raises(ValueError):
        env.step(bad)
    assert env.steps == 0


def test_optimal_plan_length_on_paper_layout():
    assert optimal_steps(load_layout("paper"), 2) == 11


def test_render_ansi_shows_the_map():
    env = GridTransport(load_layout("paper"), 2)
    env.reset()
    text = env.render_ansi()
    rows = text.splitlines()
    assert rows[0] == "= = = = = = = ="
    assert rows[1] == ". # # # . . . ."
    assert rows[3] == ". . . T . . # ."
    assert rows[6] == ". 1 . . . . 2 ."
    assert "1:free" in rows[7]


def test_random_layouts_are_seeded_and_solvable():
    a, b, c = random_layout(7), random_layout(7), random_layout(8)
    assert a == b and a != c
    for lay in (a, c):
        assert optimal_steps(lay, 2) is not None
        assert all(y == 1 for _, y in lay.starts)


def test_layout_errors_are_clear(tmp_path):
    """(A missing file, an unknown built-in, bad TOML: tests/test_worlds.py, for each world.)"""
    bad = tmp_path / "bad.toml"
    bad.write_text("target = [4, 7]\nstarts = [[1, 1], [2, 1]]\n")
    with pytest.raises(ValueError, match="home row"):
        load_layout(bad)
    with pytest.raises(ValueError, match="start cells"):
        GridTransport(Layout("one", (4, 4), frozenset(), ((1, 1),)), 2)
