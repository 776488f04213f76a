"""Reproduce the paper's first phase on the grid (section 4.1): how many training episodes
until the greedy joint policy of the WoLF-PHC robots delivers the target from the start,
and how long that greedy path is against the exact optimum.  The paper reports that the
Q-tables converge after 24 trials.

Table 1's "exponential decay factor" lambda = 0.5 is ambiguous, so three readings run:

* ``eps-decay``:  epsilon <- lambda * epsilon after every episode (the spec's default);
* ``trace``:      an eligibility trace Q(lambda) with constant epsilon;
* ``both``:       both at once.

Every (reading, seed) is an in-process run of ``deploy/specs/grid-paper.toml`` with a
greedy check after every episode.  Run from the project root::

    python bench/reproduce_grid.py [--seeds 10] [--episodes 100] [--png docs/reproduce_grid.png]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _machine import machine_info, machine_line  # noqa: E402

from deploy.local import train_local  # noqa: E402
from deploy.spec import load_spec  # noqa: E402

PAPER_TRIALS = 24
READINGS = {
    "eps-decay": {"epsilon_decay": 0.5, "trace_lambda": 0.0},
    "trace": {"epsilon_decay": 1.0, "trace_lambda": 0.5},
    "both": {"epsilon_decay": 0.5, "trace_lambda": 0.5},
}


def one_run(job: tuple[str, int, int]) -> dict:
    reading, seed, episodes = job
    spec = load_spec(ROOT / "deploy" / "specs" / "grid-paper.toml")
    spec = replace(spec, learner=replace(spec.learner, **READINGS[reading]))
    spec = spec.with_overrides(seed=seed, episodes=episodes, name=f"repro-{reading}-{seed}")
    t0 = time.perf_counter()
    result = train_local(spec)
    seconds = time.perf_counter() - t0
    report = result.report
    return {
        "reading": reading,
        "seed": seed,
        "seconds": round(seconds, 2),
        "first": report["convergence"]["episodes_to_first_greedy_delivery"],
        "stable": report["convergence"]["episodes_to_stable_greedy"],
        "final_delivers": report["greedy"]["delivered"],
        "final_steps": report["greedy"]["steps"],
        "optimum": report["greedy"]["optimal_steps"],
        "deliveries": report["training"]["deliveries"],
        "states": report["learners"][0]["states"],
        "greedy_by_episode": [bool(r.get("greedy_delivered")) for r in result.records],
    }


def _median(xs):
    return statistics.median(xs) if xs else None


def summarise(runs: list[dict], episodes: int) -> dict:
    out = {}
    for reading in READINGS:
        rs = [r for r in runs if r["reading"] == reading]
        firsts = [r["first"] for r in rs if r["first"] is not None]
        stables = [r["stable"] for r in rs if r["stable"] is not None]
        paths = [r["final_steps"] for r in rs if r["final_delivers"]]
        opt = rs[0]["optimum"]
        curve = [sum(r["greedy_by_episode"][e] for r in rs) / len(rs) for e in range(episodes)]
        out[reading] = {
            "seeds": len(rs),
            "first_median": _median(firsts),
            "first_range": [min(firsts), max(firsts)] if firsts else None,
            "first_reached": len(firsts),
            "by_paper_trials": sum(1 for f in firsts if f <= PAPER_TRIALS),
            "stable_median": _median(stables),
            "stable_reached": len(stables),
            "final_delivers": sum(r["final_delivers"] for r in rs),
            "final_path_median": _median(paths),
            "final_path_range": [min(paths), max(paths)] if paths else None,
            "optimum": opt,
            "ratio_median": round(_median(paths) / opt, 2) if paths else None,
            "deliveries_median": _median([r["deliveries"] for r in rs]),
            "curve": curve,
        }
    return out


def table(summary: dict, episodes: int) -> str:
    head = (
        "| reading | greedy delivers first after (median, range) | seeds by episode 24 | "
        "stable from (median) | final greedy path (median, range) | ratio to optimum | "
        "training deliveries (median) |\n|---|---|---|---|---|---|---|"
    )
    rows = [head]
    for name, s in summary.items():
        n = s["seeds"]
        first = (
            f"{s['first_median']:g} ({s['first_range'][0]}-{s['first_range'][1]}), "
            f"{s['first_reached']}/{n} seeds"
            if s["first_reached"]
            else f"never in {episodes}"
        )
        stable = (
            f"{s['stable_median']:g} ({s['stable_reached']}/{n} seeds)"
            if s["stable_reached"]
            else "-"
        )
        path = (
            f"{s['final_path_median']:g} ({s['final_path_range'][0]}-{s['final_path_range'][1]}),"
            f" {s['final_delivers']}/{n} deliver"
            if s["final_delivers"]
            else "none deliver"
        )
        ratio = f"{s['ratio_median']:.2f}" if s["ratio_median"] else "-"
        rows.append(
            f"| {name} | {first} | {s['by_paper_trials']}/{n} | {stable} | {path} "
            f"(optimum {s['optimum']}) | {ratio} | {s['deliveries_median']:g}/{episodes} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=10, help="seeds per reading (default 10)")
    p.add_argument("--episodes", type=int, default=100, help="episodes per run (default 100)")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "reproduce_grid.json")
    p.add_argument("--png", type=Path, default=ROOT / "bench" / "out" / "reproduce_grid.png")
    args = p.parse_args(argv)

    jobs = [(r, s, args.episodes) for r in READINGS for s in range(args.seeds)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        runs = list(pool.map(one_run, jobs))
    summary = summarise(runs, args.episodes)
    print(
        f"grid-paper, 2 agents, Table 1 parameters, {args.seeds} seeds x {args.episodes} "
        f"episodes per reading; {time.perf_counter() - t0:.0f} s on {machine_line(machine_info())}"
    )
    print(table(summary, args.episodes))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"summary": summary, "runs": runs}, indent=1) + "\n")
    try:
        from viewer.plots import study_curves

        study_curves(
            {k: v["curve"] for k, v in summary.items()},
            args.png,
            title=f"WoLF-PHC on the paper grid: {args.seeds} seeds per reading of lambda",
            paper=PAPER_TRIALS,
        )
        print(f"wrote {args.out} and {args.png}")
    except ImportError:
        print(f"wrote {args.out} (no plot: matplotlib is not installed)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
