"""Start sets of the evaluation: the world's own (``World.evaluation_starts``), and the
grid's ``random-free``, a seeded sample of distinct free cells anywhere below the home row
from which the task is solvable (a harder set than the paper's bottom row)."""

from __future__ import annotations

import random

from world.base import World
from world.grid import optimal_steps
from world.grid_types import FREE, GridState, Layout


def random_free_starts(
    layout: Layout, n_agents: int, count: int = 100, seed: int = 0
) -> list[tuple[tuple[int, int], ...]]:
    cells = [
        (x, y)
        for y in range(1, layout.home_row)
        for x in range(1, layout.width + 1)
        if (x, y) not in layout.obstacles and (x, y) != layout.target
    ]
    rng = random.Random(seed)
    out: list[tuple[tuple[int, int], ...]] = []
    tries = 0
    while len(out) < count and tries < 50 * count:
        tries += 1
        s = tuple(rng.sample(cells, n_agents))
        if s not in out and optimal_steps(layout, n_agents, start_state(layout, s)) is not None:
            out.append(s)
    return out


def start_sets(env: World) -> list[str]:
    names = list(env.evaluation_starts())
    return [*names, "random-free"] if env.kind == "grid" else names


def start_set(env: World, name: str, *, count: int = 100, seed: int = 0) -> list:
    """The named set of starts of ``env`` (ValueError naming the sets it has)."""
    sets = env.evaluation_starts()
    if name in sets:
        return list(sets[name])
    if name == "random-free" and env.kind == "grid":
        return random_free_starts(env.layout, env.n_agents, count, seed)
    raise ValueError(f"the {env.kind} world has no start set {name!r}; it has {start_sets(env)}")


def start_state(layout: Layout, starts) -> GridState:
    """The grid state with the agents at ``starts``, nothing grasped, the target in place."""
    return GridState(tuple(starts), (FREE,) * len(starts), layout.target)
