"""The results of a run: the greedy joint policy from the world's reference start (against
the exact optimum where the world knows it), convergence, training speed; printed as text,
and written as ``runs/<name>/report.md`` with its PNGs.

``report.md`` is written after every ``wolfpack up`` and ``wolfpack train`` (and again after
``wolfpack eval``), entirely from what the run left in its directory: ``report.json``,
``episodes.jsonl``, ``eval-<starts>.json``, ``run.rrd``.  So it can be rewritten at any time::

    learning.png            every agent's return and the steps per episode
    greedy-path.png         the final greedy joint path on the map (Figure 4)
    eval-<starts>.png       delivered paths per method (written by the evaluation)
    eval-<starts>-summary.png   success rate and path ratio per method
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

from agents.evaluate import greedy_rollout
from agents.robot import Robot
from deploy.eval_report import evaluation_failure
from storage.rundir import RunDir
from world.base import World
from world.grid import draw_path

__all__ = ["convergence", "draw_path", "format_report", "greedy_check", "write_report"]

log = logging.getLogger("wolfpack.report")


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
        f"  training steps           {t['steps']:,}  ({_rate(t['steps_per_second'])} steps/s"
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


def _rate(v) -> str:
    return "-" if v is None else f"{v:,.0f}"


def _us(v) -> str:
    return "-" if v is None else f"{v} us"


def bus_figures(bus: dict) -> str:
    """The bus line of a report: ticks/s, tick latency, resends and drops of every world
    process the run had (``whole_run``)."""
    lat = bus.get("tick_latency_us") or {}
    drops = sum((bus.get("drops") or {}).values())
    worlds = bus.get("processes", 1)
    over = f" (over {worlds} world processes)" if worlds > 1 else ""
    return (
        f"{_rate(bus.get('ticks_per_second'))} ticks/s, tick latency p50 {_us(lat.get('p50'))}, "
        f"p99 {_us(lat.get('p99'))}, {bus.get('resends', 0)} resends, {drops} drops{over}"
    )


def format_bus(bus: dict) -> str:
    return f"  bus                      {bus_figures(bus)}"


# -- report.md ------------------------------------------------------------------------------
def _table(rows: list[tuple[str, str]]) -> list[str]:
    return ["| | |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)]


def write_report(run_dir: RunDir, env=None) -> Path:
    """Draw the PNGs (if matplotlib is installed) and write ``report.md``; returns its path.
    ``env`` is the run's world: the greedy path is drawn on its map (the grid's; other worlds
    get no greedy-path picture yet)."""
    layout = env.layout if getattr(env, "kind", None) == "grid" else None
    report = json.loads((run_dir.path / "report.json").read_text())
    records = run_dir.read_episodes()
    name = report["run"]
    pngs: dict[str, str] = {}
    try:
        from viewer import plots

        title = f"{name} ({report['mode']}, seed {report['seed']})"
        plots.learning_curves(records, run_dir.path / "learning.png", title=title,
                              optimum=report["greedy"].get("optimal_steps"))  # fmt: skip
        pngs["learning"] = "learning.png"
        g = report["greedy"]
        if layout is not None and g.get("path"):
            verdict = (f"delivers in {g['steps']} steps (optimum {g['optimal_steps']})"
                       if g["delivered"] else "does not deliver")  # fmt: skip
            plots.greedy_path(layout, g["path"], run_dir.path / "greedy-path.png",
                              title=f"{name}: greedy joint policy {verdict}")  # fmt: skip
            pngs["greedy"] = "greedy-path.png"
    except ImportError:
        log.info("matplotlib is not installed: report.md without plots (wolfpack[viewer])")
        plots = None
    evaluations = []
    for f in sorted(run_dir.path.glob("eval-*.json")):
        try:
            ev = json.loads(f.read_text())
            methods = ev["methods"]
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("%s is not an evaluation report (%s); left out of report.md", f, exc)
            continue
        summary = f.with_name(f.stem + "-summary.png")
        if plots is not None and methods:
            plots.method_summary(methods, summary, title=f"{name}: {ev.get('starts')} starts")
        evaluations.append((f, ev, summary))
    text = "\n".join(_markdown(run_dir, report, records, pngs, evaluations)) + "\n"
    out = run_dir.path / "report.md"
    out.write_text(text)
    return out


def _markdown(run_dir, report, records, pngs, evaluations) -> list[str]:
    t, g = report["training"], report["greedy"]
    lines = [f"# Run `{report['run']}`", ""]
    for f, ev, _ in evaluations:
        failed = evaluation_failure(ev)
        if failed:
            lines += [f"**The evaluation `{f.name}` failed: {failed}.**", ""]
    lines += [
        f"{report['agents']} agents, {report['episodes']} episodes, seed {report['seed']}, "
        f"{report['mode']}; spec `spec.toml` (digest `{report['spec_digest']}`).",
        "",
    ]
    rows = [
        ("training steps", f"{t['steps']:,} ({_rate(t['steps_per_second'])} steps/s)"),
        ("deliveries in training", f"{t['deliveries']}/{report['episodes']}"),
    ]
    conv = report.get("convergence", {})
    if conv.get("episodes_to_first_greedy_delivery") is not None:
        rows.append(("greedy policy first delivers", f"after episode "
                     f"{conv['episodes_to_first_greedy_delivery']}"))  # fmt: skip
    opt = g.get("optimal_steps")
    optimum = f"exact optimum {opt}" if opt else "no exact optimum for this world"
    if g["delivered"]:
        ratio = f" (ratio {g['ratio']:.2f})" if g.get("ratio") else ""
        rows.append(("final greedy path", f"{g['steps']} steps; {optimum}{ratio}"))
    else:
        rows.append(("final greedy path", f"does not deliver; {optimum}"))
    rows.append(("states visited", ", ".join(f"agent {a['id']}: {a['states']:,}"
                                            for a in report["learners"])))  # fmt: skip
    bus = report.get("bus")
    if bus:
        rows.append(("bus", bus_figures(bus)))
    lines += [*_table(rows), ""]
    if "learning" in pngs:
        lines += ["## Learning curves", "", f"![learning curves]({pngs['learning']})", ""]
    if "greedy" in pngs:
        lines += ["## Greedy path", "", f"![greedy path]({pngs['greedy']})", ""]
    for f, ev, summary in evaluations:
        lines += [
            f"## Evaluation from {ev.get('n_starts', '?')} {ev.get('starts', '?')} starts",
            "",
            f"Greedy Q-tables; where a table does not know the state the approximator answers "
            f"(`{ev.get('ask', '?')}`{', over the bus' if ev.get('via_bus') else ''}). "
            f"From `{f.name}`.",
            "",
            "| method | delivered | success rate | mean steps | mean ratio to optimum "
            "| approximator share |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for m in ev["methods"]:
            lines.append(
                f"| {m['method']} | {m['delivered']}/{m['starts']} | {_num(m['success_rate'])} "
                f"| {_num(m['mean_steps'])} | {_num(m['mean_ratio'])} "
                f"| {_num(m['approximator_share'])} |"
            )
        lines.append("")
        if summary.is_file():
            lines += [f"![success rate and path ratio per method]({summary.name})", ""]
        paths_png = f.with_suffix(".png")
        if paths_png.is_file():
            lines += [f"![delivered paths per method]({paths_png.name})", ""]
    files = [
        "`spec.toml` (re-runnable), `episodes.jsonl`, `report.json`, `agent-<id>/snapshot*.msgpack`"
    ]
    if (run_dir.path / "run.rrd").is_file():
        files.append("`run.rrd`, the Rerun recording: `rerun run.rrd`")
    stats = sorted(p.name for p in run_dir.path.glob("*.stats.json"))
    if stats:
        files.append("process stats: " + ", ".join(f"`{s}`" for s in stats))
    lines += ["## Files", "", *(f"- {x}" for x in files)]
    return lines


def _num(v) -> str:
    if v is None:
        return "-"
    return f"{v:.2f}" if isinstance(v, float) else str(v)
