"""``wolfpack study``: one experiment, one file (:mod:`study`): its runs in worker processes or
on Dask, resumable, then the tidy table and ``study.md`` with its plots."""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path


def add_study(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "study",
        help="run a study file: specs x overrides x seeds, checked, aggregated with intervals",
        description="Run every cell (a spec with one choice of the study's overrides) once per "
        "seed in this machine's worker processes or on Dask, each run's result kept as a file "
        "when it finishes (--resume keeps them), then write the tidy table (results.csv, "
        "results.json), the aggregates (IQM, median, mean with 95 %% stratified bootstrap "
        "intervals, probability of improvement) and study.md with its plots into --out. "
        "The study file is checked whole before any run starts (docs/studies.md).",
    )
    p.add_argument("file", type=Path, metavar="FILE.toml", help="the study file")
    p.add_argument("--jobs", type=int, default=2, help="runs at once (worker processes; 2)")
    p.add_argument(
        "--engine",
        choices=["processes", "dask"],
        default="processes",
        help="processes: a pool of this machine's; dask: Dask distributed, a "
        "LocalCluster of --jobs worker processes or --scheduler's (default processes)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="with --engine dask: an existing scheduler (tcp://HOST:PORT) whose "
        "workers have wolfpack installed",
    )
    p.add_argument("--out", type=Path, help="where the results go (default runs/studies/<name>)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the finished runs found in --out and run the rest",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="check the study file and list its cells and runs; run nothing",
    )
    p.add_argument(
        "--report",
        action="store_true",
        help="rewrite the tables and plots from the results in --out (a study not run through: "
        "the seeds every cell has finished); run nothing",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress display")
    p.set_defaults(func=cmd_study)


def cmd_study(args: argparse.Namespace) -> int:
    from study.design import load_study
    from study.engine import jobs_of, read_result, run_study
    from study.report import write_outputs

    study = load_study(args.file)
    out = args.out or Path("runs") / "studies" / study.name
    runs = study.runs()
    print(
        f"study {study.name}: {len(study.cells)} cells x {len(study.seeds)} seeds = "
        f"{len(runs)} runs of {study.episodes:,} episodes"
    )
    if args.check:
        for c in study.cells:
            print(f"  {c.id:<40} {c.label}")
        return 0
    command = (
        " ".join(["wolfpack study", *sys.argv[2:]])
        if len(sys.argv) > 2
        else (f"wolfpack study {args.file}")
    )
    load_before = _load()
    if args.report:
        study, results = _kept(study, out)
        if not results:
            print(
                f"wolfpack: error: {out}: no seed has a result for every cell (run the "
                "study, or --resume it)",
                file=sys.stderr,
            )
            return 2
        info = {
            "command": command,
            "engine": "-",
            "jobs": "-",
            "ran": 0,
            "kept": len(results),
            "wall_seconds": 0.0,
        }
    else:
        try:
            results, info = run_study(
                study,
                out,
                jobs=args.jobs,
                engine=args.engine,
                resume=args.resume,
                scheduler=args.scheduler,
                progress=not args.no_progress,
            )
        except KeyboardInterrupt:
            kept = sum(read_result(out, j) is not None for j in jobs_of(study))
            print(
                f"wolfpack study: interrupted; {kept} of {len(runs)} runs kept in {out} "
                "(--resume runs the rest)",
                file=sys.stderr,
            )
            raise
        info["command"] = command
    info.update({"load_before": load_before, "load_after": _load(), "machine": _machine()})
    written = write_outputs(study, results, out, info)
    print(
        f"  {info['ran']} runs ran, {info['kept']} kept; {info['wall_seconds']:.0f} s wall "
        f"(load {load_before} -> {info['load_after']})"
    )
    print(f"  {written['rows']} rows in {out / 'results.csv'}; report {out / 'study.md'}")
    return 0


def _kept(study, out: Path):
    """The study cut to the seeds whose every cell has a kept result (all of them once it
    has run through), and those results, in the study's order."""
    from dataclasses import replace

    from study.engine import jobs_of, read_result

    found = {(j["cell"], j["seed"]): read_result(out, j) for j in jobs_of(study)}
    seeds = tuple(s for s in study.seeds if all(found[c.id, s] for c in study.cells))
    if seeds != study.seeds:
        shown = ", ".join(map(str, seeds)) or "none"
        print(f"  a partial report: seeds {shown} of {len(study.seeds)} have every cell's result")
    study = replace(study, seeds=seeds)
    return study, [found[c.id, s] for c, s in study.runs()]


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores, {platform.python_implementation()} "
        f"{platform.python_version()}, {platform.system()}"
    )
