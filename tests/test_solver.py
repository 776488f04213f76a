"""The exact solver: A* agrees with breadth-first search, and its plans really deliver."""

import pytest

from world.grid import GridTransport, load_layout, optimal_plan, optimal_steps, random_layout
from world.grid_types import HOLD_LEFT, HOLD_RIGHT, GridState, Layout
from world.solver import carry_distances


def run_plan(layout, n, plan, state=None):
    env = GridTransport(layout, n, max_steps=10_000)
    env.reset()
    if state is not None:
        env.set_state(state)
    res = None
    for actions in plan:
        assert not env.done
        res = env.step(list(actions))
    return res


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("n", [1, 2])
def test_astar_equals_breadth_first_search(seed, n):
    layout = random_layout(seed, n_agents=n, n_obstacles=8)
    assert optimal_steps(layout, n) == optimal_steps(layout, n, heuristic=False)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_optimal_plans_deliver_in_exactly_their_length(n):
    layout = load_layout("paper")
    plan = optimal_plan(layout, n)
    res = run_plan(layout, n, plan)
    assert res.terminated and sum(res.rewards) == 10.0 * n


def test_solves_from_any_state_including_mid_carry():
    layout = load_layout("paper")
    carrying = GridState(((4, 5), (6, 5)), (HOLD_LEFT, HOLD_RIGHT), (5, 5))
    plan = optimal_plan(layout, 2, carrying)
    assert len(plan) == carry_distances(layout, (HOLD_LEFT, HOLD_RIGHT))[(5, 5)]
    assert run_plan(layout, 2, plan, carrying).terminated
    # one agent already holding, the other still on its way
    # (5, 3) -> (5, 4) and grasp: 2 steps, then the 5-step carry
    half = GridState(((3, 4), (5, 3)), (HOLD_LEFT, 0), (4, 4))
    assert optimal_steps(layout, 2, half) == 2 + 5


def test_unsolvable_layouts_give_none():
    boxed = Layout("boxed", (4, 4), frozenset({(4, 5), (3, 5), (5, 5)}), ((1, 1), (8, 1)))
    blocked_home = Layout(
        "blocked", (4, 3), frozenset((x, 6) for x in range(1, 9)), ((1, 1), (8, 1))
    )
    assert optimal_steps(blocked_home, 2) is None
    assert optimal_steps(boxed, 2) is not None  # it can slide sideways first
