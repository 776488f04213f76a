"""Exact minimum-step solver for the grid transport task (evaluation only).

It searches the joint state (every agent's cell and grasp, the target's cell) with the very
rules of the :class:`world.grid.GridTransport` it is given, so it can never disagree with the
environment.  The agents never see it; it gives the optimum that learned paths are compared
against (:func:`world.grid.optimal_steps`, ``GridTransport.optimal_steps``).

The search is A* with a consistent heuristic, so the first delivery it pops is optimal:
``h = max_i d_i + c``, where ``d_i`` is agent i's obstacle-aware distance to the nearest
holdable side of the target plus the grasping move (0 once it holds), and ``c`` is the exact
carrying distance of the group.  Other agents can only delay an agent, so ``h`` never
overestimates.  ``heuristic=False`` turns it into plain breadth-first search (tests compare
the two).
"""

from __future__ import annotations

import heapq
import itertools
from collections import deque

from world.grid_types import FREE, N_ACTIONS, STAND, GridState, Layout

_GROUP_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))
# Offsets of the holder on each side (left, right, below, above) relative to the target.
_SIDE_OFFSETS = ((-1, 0), (1, 0), (0, -1), (0, 1))


def _free(layout: Layout, x: int, y: int) -> bool:
    return 1 <= x <= layout.width and 1 <= y <= layout.height and (x, y) not in layout.obstacles


def carry_distances(layout: Layout, held_sides: tuple[int, ...]) -> dict[tuple[int, int], int]:
    """Exact steps to delivery for a fully-grasped group, by target cell.

    ``held_sides`` are the grasp values in use (1 left, 2 right, 3 below, 4 above); they fix the
    group's footprint.  Group moves are reversible (a shift is legal iff its destination cells
    are free), so a breadth-first search outward from the delivering placements is exact.
    """
    offs = [(0, 0)] + [_SIDE_OFFSETS[g - 1] for g in sorted(set(held_sides))]

    def fits(tx: int, ty: int) -> bool:
        return all(_free(layout, tx + dx, ty + dy) for dx, dy in offs)

    def delivered(tx: int, ty: int) -> bool:
        return max(ty + dy for _, dy in offs) >= layout.home_row

    dist: dict[tuple[int, int], int] = {}
    frontier: deque[tuple[int, int]] = deque()
    for tx in range(1, layout.width + 1):
        for ty in range(1, layout.height + 1):
            if fits(tx, ty) and delivered(tx, ty):
                dist[(tx, ty)] = 0
                frontier.append((tx, ty))
    while frontier:
        tx, ty = frontier.popleft()
        for dx, dy in _GROUP_MOVES:
            nxt = (tx + dx, ty + dy)
            if nxt not in dist and fits(*nxt):
                dist[nxt] = dist[(tx, ty)] + 1
                frontier.append(nxt)
    return dist


def _cell_distances(layout: Layout, sources: list[tuple[int, int]]) -> dict:
    """Breadth-first distances over free cells (the target's cell is blocked) from sources."""
    dist = {s: 0 for s in sources if _free(layout, *s) and s != layout.target}
    frontier = deque(dist)
    while frontier:
        x, y = frontier.popleft()
        for dx, dy in _GROUP_MOVES:
            c = (x + dx, y + dy)
            if c not in dist and c != layout.target and _free(layout, *c):
                dist[c] = dist[(x, y)] + 1
                frontier.append(c)
    return dist


def shortest_plan(
    env, state: GridState | None = None, *, heuristic: bool = True, max_expansions: int = 2_000_000
) -> list[tuple[int, ...]] | None:
    """A shortest list of joint actions from ``state`` (default: the layout's start) to
    delivery, or None if delivery is impossible.  RuntimeError past ``max_expansions``.

    ``env`` is a :class:`world.grid.GridTransport` given to the search: its rules expand every
    state (it is reset and moved around, so give it one of its own, with a large
    ``max_steps``).  A ``state`` whose agents all hold may have the target anywhere; before
    that the target is on its layout cell.
    """
    layout, n_agents = env.layout, env.n_agents
    if state is None:
        env.reset()
        state = env.state()
    state = GridState(state.cells, state.grasps, state.target, 0)
    n_sides = env.n_sides
    # Side sets a fully-grasped group can end up with: all sides for two or more agents (one
    # agent a side), either side for a lone agent.
    full_sets = [tuple(range(1, n_sides + 1))] if n_agents >= 2 else [(1,), (2,)]
    carry = {sides: carry_distances(layout, sides) for sides in full_sets}
    tx, ty = layout.target
    sides = [(tx + dx, ty + dy) for dx, dy in _SIDE_OFFSETS[:n_sides]]
    to_side = _cell_distances(layout, sides)
    inf = 1 << 40

    def h(s: GridState) -> int:
        if not heuristic:
            return 0
        if all(s.grasps):
            return carry[tuple(sorted(set(s.grasps)))].get(s.target, inf)
        approach = max(
            0 if g != FREE else to_side.get(c, inf) + 1
            for c, g in zip(s.cells, s.grasps, strict=True)
        )
        return approach + min(c.get(s.target, inf) for c in carry.values())

    def key(s: GridState) -> tuple:
        return s.cells, s.grasps, s.target

    h0 = h(state)
    if h0 >= inf:
        return None
    parent: dict[tuple, tuple[tuple, tuple[int, ...]] | None] = {key(state): None}

    def plan_to(k: tuple, last: tuple[int, ...]) -> list[tuple[int, ...]]:
        actions = [last]
        while parent[k] is not None:
            k, a = parent[k]
            actions.append(a)
        return actions[::-1]

    best = {key(state): 0}
    tie = itertools.count()
    heap = [(h0, 0, next(tie), state)]
    expansions = 0
    while heap:
        _, cost, _, s = heapq.heappop(heap)
        if best.get(key(s), inf) < cost:
            continue
        expansions += 1
        if expansions > max_expansions:
            raise RuntimeError(f"solver gave up after {max_expansions} expansions")
        for actions in _joint_actions(s, n_agents):
            env.set_state(s)
            _, delivered = env._advance(actions)
            if delivered:
                return plan_to(key(s), tuple(actions))
            nxt = env.state()
            nxt = GridState(nxt.cells, nxt.grasps, nxt.target, 0)
            k = key(nxt)
            if cost + 1 < best.get(k, inf):
                hn = h(nxt)
                if hn >= inf:
                    continue
                best[k] = cost + 1
                parent[k] = (key(s), tuple(actions))
                heapq.heappush(heap, (cost + 1 + hn, cost + 1, next(tie), nxt))
    return None


def _joint_actions(s: GridState, n_agents: int):
    """Joint actions worth trying: holders' actions do nothing until the group holds, and a
    holding group only moves on unanimous moves."""
    if all(s.grasps):
        return [(a,) * n_agents for a in range(N_ACTIONS) if a != STAND]
    choices = [range(N_ACTIONS) if g == FREE else (STAND,) for g in s.grasps]
    return itertools.product(*choices)
