"""The cooperative transport task on a grid (paper section 4.1, Figure 3).

n robots (default 2) that are never told where the obstacles are must reach a target, grasp
it together and carry it to the home base (the top row).  Rules, as implemented here:

* Actions (paper order, 0-based): 0 left, 1 right, 2 down, 3 up, 4 stand.  Moves are
  simultaneous.
* A free agent's move fails, and the agent stays, if the destination is outside the grid, an
  obstacle, a cell another agent occupies now, or a cell another agent also tries to enter
  ("they will stop if the target cell is not empty").
* Grasping: trying to move into the target's cell from the cell to its left grasps it on
  that side, g = left (from the right: g = right; with three or more agents also from
  below, and with four from above).  The agent receives reward 1 and holds on: its later
  actions do nothing until every agent holds the target.
* Carrying: once every agent holds, the group (target and holders) moves one cell only if
  every agent chose the same move and every destination cell is free; otherwise nobody moves.
* Delivery: when the carried group reaches the home row (for up to three agents that is the
  target itself entering it), every agent receives reward 10 and the episode terminates.
  Episodes are truncated after ``max_steps`` steps.

The observation of every agent is the joint state of the paper, s = [x1, y1, g1, x2, y2, g2,
...] with g in {0 free, 1 left, 2 right, 3 below, 4 above}; the target and the obstacles are
not part of it.  :attr:`GridTransport.observation_space` indexes it bijectively.
"""

from __future__ import annotations

import itertools
import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from world import solver
from world.base import DELIVERED, STEP_LIMIT, Observation, Start, StepResult, World
from world.grid_types import (
    ACTION_NAMES,
    FREE,
    GRASP_NAMES,
    HOLD_ABOVE,
    HOLD_BELOW,
    HOLD_LEFT,
    HOLD_RIGHT,
    N_ACTIONS,
    STAND,
    GridState,
    Layout,
    grasp_sides,
)
from world.layout_files import builtin_names, read_layout_toml
from world.spaces import MultiDiscrete

# The side an agent ends up holding when it moves into the target with a given action.
_SIDE_OF_ACTION = (HOLD_RIGHT, HOLD_LEFT, HOLD_ABOVE, HOLD_BELOW, FREE)

_new = tuple.__new__

GRASP_REWARD = 1.0
DELIVERY_REWARD = 10.0
MAX_AGENTS = 4


def builtin_layouts() -> list[str]:
    return builtin_names("layouts")


def bottom_row_starts(layout: Layout, n_agents: int) -> list[tuple[tuple[int, int], ...]]:
    """Every assignment of ``n_agents`` agents to distinct free bottom-row cells, in
    lexicographic order (the paper's random starts of Figures 6-7)."""
    cells = [
        (x, 1)
        for x in range(1, layout.width + 1)
        if (x, 1) not in layout.obstacles and (x, 1) != layout.target
    ]
    return list(itertools.permutations(cells, n_agents))


def load_layout(name_or_path: str | Path) -> Layout:
    """A built-in layout by name (``paper``) or a layout TOML file by path."""
    table = read_layout_toml(name_or_path, "layouts", "layout")
    try:
        return Layout.from_dict(table)
    except ValueError as exc:
        raise ValueError(f"layout file {name_or_path}: {exc}") from None


def random_layout(
    seed: int,
    *,
    n_agents: int = 2,
    n_obstacles: int = 6,
    width: int = 8,
    height: int = 7,
    max_tries: int = 1000,
) -> Layout:
    """A seeded random layout whose task the exact solver proves solvable.

    Agents start on distinct bottom-row cells; the target lies strictly between the bottom
    and home rows, with room for its holders.
    """
    if not 1 <= n_agents <= MAX_AGENTS:
        raise ValueError(f"n_agents must be in 1..{MAX_AGENTS}")
    rng = random.Random(seed)
    for _ in range(max_tries):
        target = (rng.randint(2, width - 1), rng.randint(2, height - 2))
        starts = tuple((x, 1) for x in rng.sample(range(1, width + 1), n_agents))
        reserved = {target, *starts}
        free = [
            (x, y) for x in range(1, width + 1) for y in range(1, height) if (x, y) not in reserved
        ]
        obstacles = frozenset(rng.sample(free, min(n_obstacles, len(free))))
        layout = Layout(
            name=f"random-{seed}",
            target=target,
            obstacles=obstacles,
            starts=starts,
            width=width,
            height=height,
            home_row=height,
        )
        if optimal_steps(layout, n_agents) is not None:
            return layout
    raise RuntimeError(f"no solvable random layout found in {max_tries} tries (seed {seed})")


class GridTransport(World):
    """The transport task as a plain simultaneous-move environment (no I/O, no randomness).

    ``reset()`` starts an episode from the layout's start cells (or given ones) and returns the
    joint observation; ``step(actions)`` applies one joint action.  Every agent observes the
    joint state, so :attr:`observation_space` and :attr:`state_space` are one space.
    """

    kind = "grid"
    n_actions = N_ACTIONS
    action_names = ACTION_NAMES

    def __init__(self, layout: Layout, n_agents: int = 2, max_steps: int = 500) -> None:
        if not 1 <= n_agents <= MAX_AGENTS:
            raise ValueError(f"n_agents must be in 1..{MAX_AGENTS}, got {n_agents}")
        if len(layout.starts) < n_agents:
            raise ValueError(
                f"layout {layout.name!r} has {len(layout.starts)} start cells, need {n_agents}"
            )
        if max_steps < 1:
            raise ValueError("max_steps must be >= 1")
        self.layout = layout
        self.n_agents = n_agents
        self.max_steps = max_steps
        self.n_sides = grasp_sides(n_agents)
        w, h = layout.width, layout.height
        self._stride = stride = w + 2  # cells are p = x + stride * y, with a wall border
        self._blocked = bytearray(stride * (h + 2))
        for p in range(len(self._blocked)):
            x, y = p % stride, p // stride
            if x < 1 or x > w or y < 1 or y > h or (x, y) in layout.obstacles:
                self._blocked[p] = 1
        self._dp = (-1, 1, -stride, stride, 0)
        self._x = [p % stride for p in range(len(self._blocked))]
        self._y = [p // stride for p in range(len(self._blocked))]
        self._home = layout.home_row
        low, high = [], []
        for _ in range(n_agents):
            low += [1, 1, 0]
            high += [w, h, self.n_sides]
        self.observation_space = self.state_space = MultiDiscrete(tuple(low), tuple(high))
        self._starts: dict[str, tuple[Start, ...]] | None = None
        self._pos: list[int] = []
        self._g: list[int] = []
        self._target = 0
        self._carrying = False
        self._t = 0
        self._done = True
        self._outcome = None

    # -- episode ---------------------------------------------------------------------------
    def reset(self, start: Start | None = None, *, episode: int | None = None) -> tuple[int, ...]:
        """Start from the cells ``start`` (default: the layout's start cells); the grid has
        no randomness, so ``episode`` changes nothing."""
        if start is None:
            cells = self.layout.starts[: self.n_agents]
        else:
            cells = tuple((int(c[0]), int(c[1])) for c in start)
        tx, ty = self.layout.target
        self.set_state(GridState(cells=cells, grasps=(FREE,) * self.n_agents, target=(tx, ty)))
        return self.observation()

    def observations(self) -> tuple[Observation, ...]:
        return (self.observation(),) * self.n_agents

    def step(self, actions: Sequence[int]) -> StepResult:
        self._check_step(actions)
        n = self.n_agents
        rewards, delivered = self._advance(actions)
        self._t += 1
        truncated = not delivered and self._t >= self.max_steps
        self._done = delivered or truncated
        self._outcome = DELIVERED if delivered else (STEP_LIMIT if truncated else None)
        obs = self.observation()
        # tuple.__new__ skips the named tuple's argument parsing (this runs every step)
        return _new(StepResult, (obs, rewards, delivered, truncated, (obs,) * n))

    def _advance(self, actions: Sequence[int]) -> tuple[tuple[float, ...], bool]:
        """Apply the rules to a validated joint action; return (rewards, delivered)."""
        n = self.n_agents
        pos, g, blocked, dp = self._pos, self._g, self._blocked, self._dp
        if self._carrying:
            a = actions[0]
            if a == STAND:
                return (0.0,) * n, False
            for b in actions:
                if b != a:
                    return (0.0,) * n, False
            d = dp[a]
            if blocked[self._target + d]:
                return (0.0,) * n, False
            for p in pos:
                if blocked[p + d]:
                    return (0.0,) * n, False
            self._target += d
            for i in range(n):
                pos[i] += d
            ys = self._y
            if ys[self._target] >= self._home or max(ys[p] for p in pos) >= self._home:
                return (DELIVERY_REWARD,) * n, True
            return (0.0,) * n, False

        rewards = [0.0] * n
        dest = [-1] * n
        target = self._target
        for i in range(n):
            a = actions[i]
            if g[i] or a == STAND:
                continue
            q = pos[i] + dp[a]
            if q == target:
                side = _SIDE_OF_ACTION[a]
                if side <= self.n_sides:
                    g[i] = side
                    rewards[i] = GRASP_REWARD
                continue
            if blocked[q] or q in pos:
                continue
            dest[i] = q
        for i in range(n):
            q = dest[i]
            if q < 0:
                continue
            clash = False
            for j in range(n):
                if j != i and dest[j] == q:
                    clash = True
                    dest[j] = -2  # both fail; -2 keeps later clashes with this cell visible
            if clash:
                dest[i] = -2
        for i in range(n):
            if dest[i] >= 0:
                pos[i] = dest[i]
        self._carrying = all(g)
        return tuple(rewards), False

    # -- views ------------------------------------------------------------------------------
    def observation(self) -> tuple[int, ...]:
        xs, ys, g = self._x, self._y, self._g
        out: list[int] = []
        for i, p in enumerate(self._pos):
            out += (xs[p], ys[p], g[i])
        return tuple(out)

    def state(self) -> GridState:
        xs, ys = self._x, self._y
        return GridState(
            cells=tuple((xs[p], ys[p]) for p in self._pos),
            grasps=tuple(self._g),
            target=(xs[self._target], ys[self._target]),
            steps=self._t,
        )

    def set_state(self, state: GridState) -> None:
        if len(state.cells) != self.n_agents or len(state.grasps) != self.n_agents:
            raise ValueError("state does not match the number of agents")
        s = self._stride
        pos = [x + s * y for x, y in state.cells]
        tx, ty = state.target
        target = tx + s * ty
        if len(set(pos)) != len(pos) or target in pos:
            raise ValueError(f"overlapping cells in {state}")
        for p in [*pos, target]:
            if self._blocked[p]:
                raise ValueError(f"cell ({p % s}, {p // s}) is outside the grid or an obstacle")
        self._pos = pos
        self._g = list(state.grasps)
        self._target = target
        self._carrying = all(self._g)
        self._t = state.steps
        self._done = False
        self._outcome = None

    # -- for viewers, evaluation and reports (world.base.World) --------------------------------
    def frame(self) -> dict[str, Any]:
        """``cells`` [[x, y], ...] and ``grasps`` [g, ...] of the agents, the ``target`` [x, y]."""
        xs, ys = self._x, self._y
        return {
            "cells": [[xs[p], ys[p]] for p in self._pos],
            "grasps": list(self._g),
            "target": [xs[self._target], ys[self._target]],
        }

    def scene(self) -> dict[str, Any]:
        """The layout (``width``, ``height``, ``home_row``, ``target``, ``obstacles``,
        ``starts``), the grasp names and the number of agents."""
        return {
            "kind": self.kind,
            **self.layout.to_dict(),
            "agents": self.n_agents,
            "grasp_names": list(GRASP_NAMES[: self.n_sides + 1]),
        }

    def evaluation_starts(self) -> dict[str, tuple[Start, ...]]:
        """``layout``: the layout's start cells; ``bottom-row``: every assignment of the agents
        to distinct free bottom-row cells (the paper's random starts, Figures 6-7), in
        lexicographic order."""
        if self._starts is None:
            lay = self.layout
            self._starts = {
                "layout": (tuple(lay.starts[: self.n_agents]),),
                "bottom-row": tuple(bottom_row_starts(lay, self.n_agents)),
            }
        return self._starts

    def optimal_steps(self, start: Start | None = None) -> int | None:
        """The exact optimum from ``start`` (default: the layout's starts), by the solver."""
        if start is None:
            return optimal_steps(self.layout, self.n_agents)
        cells = tuple((int(c[0]), int(c[1])) for c in start)
        state = GridState(cells, (FREE,) * self.n_agents, self.layout.target)
        return optimal_steps(self.layout, self.n_agents, state)

    def render_path(self, path: Sequence[Observation]) -> str | None:
        caption = "a, b: the agents; t: the carried target; # obstacles"
        return caption + "\n" + draw_path(self.layout, path)

    def render_ansi(self) -> str:
        """The grid as text, top row first: '#' obstacle, 'T' target, digits agents (a
        holding agent is shown in brackets on the legend line), '=' free home-row cells."""
        lay = self.layout
        where = {(self._x[p], self._y[p]): str(i + 1) for i, p in enumerate(self._pos)}
        t = (self._x[self._target], self._y[self._target]) if self._pos else lay.target
        lines = []
        for y in range(lay.height, 0, -1):
            row = []
            for x in range(1, lay.width + 1):
                if (x, y) in where:
                    row.append(where[(x, y)])
                elif (x, y) == t:
                    row.append("T")
                elif (x, y) in lay.obstacles:
                    row.append("#")
                else:
                    row.append("=" if y == lay.home_row else ".")
            lines.append(" ".join(row))
        holds = ", ".join(f"{i + 1}:{GRASP_NAMES[g]}" for i, g in enumerate(self._g))
        lines.append(f"step {self._t}  grasp {holds}")
        return "\n".join(lines) + "\n"


def draw_path(layout: Layout, path: Sequence[Sequence[int]]) -> str:
    """An episode's joint observations drawn on the map (the paper's Figure 4): each agent's
    cells as its letter (a, b, ...; '+' where two paths cross), the target's carried route
    as 't'."""
    n = len(path[0]) // 3
    marks: dict[tuple[int, int], str] = {}
    for obs in path:
        for i in range(n):
            x, y = obs[3 * i], obs[3 * i + 1]
            letter = "abcd"[i]
            old = marks.get((x, y))
            marks[(x, y)] = letter if old in (None, letter) else "+"
    # the target moves with its holders once they all hold: follow agent 0's offset
    offsets = {1: (1, 0), 2: (-1, 0), 3: (0, 1), 4: (0, -1)}
    for obs in path:
        if all(obs[3 * i + 2] for i in range(n)):
            dx, dy = offsets[obs[2]]
            marks[(obs[0] + dx, obs[1] + dy)] = "t"
    rows = []
    for y in range(layout.height, 0, -1):
        row = []
        for x in range(1, layout.width + 1):
            if (x, y) in layout.obstacles:
                row.append("#")
            elif (x, y) in marks:
                row.append(marks[(x, y)])
            elif (x, y) == layout.target:
                row.append("T")
            else:
                row.append("=" if y == layout.home_row else ".")
        rows.append(" ".join(row))
    return "\n".join(rows)


# -- the exact optimum: the solver searching with these rules ---------------------------------
def optimal_steps(
    layout: Layout,
    n_agents: int = 2,
    state: GridState | None = None,
    *,
    heuristic: bool = True,
    max_expansions: int = 2_000_000,
) -> int | None:
    """Minimum number of joint steps from ``state`` (default: the layout's start) to delivery,
    or None if delivery is impossible.  See :func:`optimal_plan`."""
    plan = optimal_plan(layout, n_agents, state, heuristic=heuristic, max_expansions=max_expansions)
    return None if plan is None else len(plan)


def optimal_plan(
    layout: Layout,
    n_agents: int = 2,
    state: GridState | None = None,
    *,
    heuristic: bool = True,
    max_expansions: int = 2_000_000,
) -> list[tuple[int, ...]] | None:
    """A shortest list of joint actions from ``state`` (default: the layout's start) to
    delivery, or None if delivery is impossible (:func:`world.solver.shortest_plan` with a
    :class:`GridTransport` of its own).  RuntimeError past ``max_expansions``."""
    rules = GridTransport(layout, n_agents, max_steps=1 << 30)
    return solver.shortest_plan(rules, state, heuristic=heuristic, max_expansions=max_expansions)
