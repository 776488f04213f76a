"""The results of a run: greedy joint policy against the exact optimum, training speed."""

from __future__ import annotations

from collections.abc import Sequence

from agents.evaluate import greedy_rollout
from agents.robot import Robot
from world.grid import GridTransport, Layout
from world.solver import optimal_steps


def greedy_check(env: GridTransport, robots: Sequence[Robot]) -> dict:
    """Greedy rollout from the layout's start: delivered?, steps, and the exact optimum."""
    roll = greedy_rollout(env, robots)
    opt = optimal_steps(env.layout, env.n_agents)
    return {
        "delivered": roll.delivered,
        "steps": roll.steps if roll.delivered else None,
        "optimal_steps": opt,
        "ratio": round(roll.steps / opt, 4) if roll.delivered and opt else None,
        "path": [list(o) for o in roll.observations],
    }


def convergence(episodes: list[dict]) -> dict:
    """From per-episode greedy checks: after how many training episodes the greedy joint
    policy first delivered, and after how many it delivered at every later check."""
    checked = [e for e in episodes if "greedy_delivered" in e]
    first = next((e["episode"] + 1 for e in checked if e["greedy_delivered"]), None)
    stable = None
    for e in reversed(checked):
        if not e["greedy_delivered"]:
            break
        stable = e["episode"] + 1
    return {"episodes_to_first_greedy_delivery": first, "episodes_to_stable_greedy": stable}


def draw_path(layout: Layout, path: list[list[int]]) -> str:
    """The greedy joint path on the map (the paper's Figure 4): each agent's cells as its
    letter (a, b, ...; '+' where two paths cross), the target's carried route as 't'."""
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


def format_report(report: dict, layout: Layout | None = None) -> str:
    g = report["greedy"]
    t = report["training"]
    conv = report.get("convergence", {})
    lines = [
        f"run {report['run']}  ({report['agents']} agents, {report['episodes']} episodes, "
        f"seed {report['seed']}, {report['mode']})",
        f"  training steps           {t['steps']:,}  ({t['steps_per_second']:,.0f} steps/s)",
        f"  deliveries in training   {t['deliveries']}/{report['episodes']}",
    ]
    first = conv.get("episodes_to_first_greedy_delivery")
    if first is not None:
        stable = conv.get("episodes_to_stable_greedy")
        lines.append(
            f"  greedy policy delivers   first after episode {first}"
            + (f", every check from episode {stable}" if stable else "")
        )
    if g["delivered"]:
        lines.append(
            f"  final greedy path        {g['steps']} steps; exact optimum {g['optimal_steps']}"
            f" (ratio {g['ratio']:.2f})"
        )
    else:
        lines.append(
            f"  final greedy path        does not deliver; exact optimum {g['optimal_steps']}"
        )
    states = "  ".join(f"agent {a['id']}: {a['states']:,}" for a in report["learners"])
    lines.append(f"  states visited           {states}")
    if layout is not None and g["delivered"]:
        lines.append("  greedy path (a, b: the agents; t: the carried target; # obstacles):")
        lines += ["      " + row for row in draw_path(layout, g["path"]).splitlines()]
    return "\n".join(lines)
