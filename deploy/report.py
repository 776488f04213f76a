"""The results of a run: the greedy joint policy from the world's reference start (against
the exact optimum where the world knows it), convergence, training speed."""

from __future__ import annotations

from collections.abc import Sequence

from agents.evaluate import greedy_rollout
from agents.robot import Robot
from world.base import World
from world.grid import draw_path

__all__ = ["convergence", "draw_path", "format_report", "greedy_check"]


def greedy_check(env: World, robots: Sequence[Robot]) -> dict:
    """Greedy rollout from the world's reference start: delivered?, steps, the optimum."""
    start = env.reference_start()
    roll = greedy_rollout(env, robots, start)
    opt = env.optimal_steps(start)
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


def format_report(report: dict, env: World | None = None) -> str:
    """The report as text; with the run's world, its picture of the greedy path."""
    g = report["greedy"]
    t = report["training"]
    conv = report.get("convergence", {})
    lines = [
        f"run {report['run']}  ({report['agents']} agents, {report['episodes']} episodes, "
        f"seed {report['seed']}, {report['mode']})",
        f"  training steps           {t['steps']:,}  ({t['steps_per_second']:,.0f} steps/s"
        + (
            f" over {t['seconds']:.1f} s of training; {report['wall_seconds']:.1f} s in all)"
            if "wall_seconds" in report
            else ")"
        ),
        f"  deliveries in training   {t['deliveries']}/{report['episodes']}",
    ]
    first = conv.get("episodes_to_first_greedy_delivery")
    if first is not None:
        stable = conv.get("episodes_to_stable_greedy")
        lines.append(
            f"  greedy policy delivers   first after episode {first}"
            + (f", every check from episode {stable}" if stable else "")
        )
    opt = g["optimal_steps"]
    if g["delivered"] and opt:
        lines.append(
            f"  final greedy path        {g['steps']} steps; exact optimum {opt}"
            f" (ratio {g['ratio']:.2f})"
        )
    elif g["delivered"]:
        lines.append(f"  final greedy path        {g['steps']} steps")
    else:
        lines.append(
            "  final greedy path        does not deliver"
            + (f"; exact optimum {opt}" if opt else "")
        )
    states = "  ".join(f"agent {a['id']}: {a['states']:,}" for a in report["learners"])
    lines.append(f"  states visited           {states}")
    picture = env.render_path(g["path"]) if env is not None and g["delivered"] else None
    if picture is not None:
        caption, *rows = picture.splitlines()
        lines.append(f"  greedy path ({caption}):")
        lines += ["      " + row for row in rows]
    return "\n".join(lines)
