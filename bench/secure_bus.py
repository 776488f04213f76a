"""Benchmark: ticks/s, tick latency and CPU of secure runs (``wolfpack up --secure``) against the
plain run, in both secure topologies.

Run from the project root, in the project's virtualenv::

    python bench/secure_bus.py                 # 3 rounds; 2 agents 100 episodes, 4 agents 30
    python bench/secure_bus.py --rounds 1 --quick
    python bench/secure_bus.py --rounds 5 --agents 2

Rows, each a real ``wolfpack up`` of ``grid-paper`` (seed 0, so the same ticks; the 4-agent
spec is a temporary copy with ``agents = 4``):

* ``plain``: world and agents are Zenoh peers of a TCP router and link directly.
* ``secure peers`` (``up --secure``): the same peers over mutual TLS, each listening on its own
  ``tls/127.0.0.1`` port and checking the access rules of the identities it links to
  (``deploy/certs.py``, ``bus/acl.py``); the router only introduces them.
* ``secure clients`` (``up --secure --mode client``): every process a client of the router
  over mutual TLS; the router checks every message, so each takes two TLS hops.

Each round plays every row for 2 and 4 agents, in an order that rotates between rounds; the
ratios to plain are taken within a round and their median reported.  Ticks/s and tick
latency come from each run's ``world-0.stats.json``.  CPU per tick is the CPU time of the
whole process tree of ``up`` (``RUSAGE_CHILDREN``: router, world, agents, approximator and
``up`` itself) beyond that of a 1-episode run of the same row in the same round (start-up:
imports, certificates, joining), divided by the extra ticks.  The load average
(``os.getloadavg``, 1 min) is read before and after every run.  The table goes to stdout,
the data to ``bench/out/secure_bus.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import machine_info, machine_line
from lockstep_bus import spec_with_agents

from bus.net import free_port

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "deploy" / "specs" / "grid-paper.toml"
DEFAULT_OUT = ROOT / "bench" / "out" / "secure_bus.json"
ROWS = {
    "plain": [],
    "secure peers": ["--secure"],
    "secure clients": ["--secure", "--mode", "client"],
}
EPISODES = {2: 100, 4: 30}
QUICK_EPISODES = {2: 30, 4: 8}
TICKS_TARGET = 0.85  # secure peers / plain, ticks/s, 2 agents
P99_TARGET = 2.0  # secure peers / plain, tick p99


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_up(tmp: Path, name: str, spec: Path, episodes: int, flags: list[str]) -> dict:
    argv = [sys.executable, "-m", "deploy.cli", "--log-level", "WARNING", "up", "--spec",
            str(spec), "--episodes", str(episodes), "--seed", "0", "--run", name,
            "--runs-dir", str(tmp), "--listen", f"tcp/127.0.0.1:{free_port()}",
            "--no-progress", "--child-log-level", "WARNING", *flags]  # fmt: skip
    load0, cpu0, t0 = os.getloadavg()[0], _cpu(), time.perf_counter()
    r = subprocess.run(argv, cwd=tmp, capture_output=True, text=True, timeout=900,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})  # fmt: skip
    wall, cpu, load1 = time.perf_counter() - t0, _cpu() - cpu0, os.getloadavg()[0]
    if r.returncode != 0:
        raise SystemExit(f"{name} failed:\n{r.stdout}\n{r.stderr}")
    w = json.loads((tmp / name / "world-0.stats.json").read_text())
    return {
        "ticks": w["ticks"],
        "ticks_per_second": w["ticks_per_second"],
        "tick_latency_us": w["tick_latency_us"],
        "resends": w["resends"],
        "drops": w["drops"],
        "wall_seconds": round(wall, 2),
        "cpu_seconds": round(cpu, 3),
        "load": [round(load0, 2), round(load1, 2)],
    }


def table(machine: dict, episodes: dict, rounds: list[dict]) -> dict:
    """Print the Markdown table of ``rounds`` (and the targets); returns the summary."""
    rows = list(ROWS)
    loads = [x for r in rounds for s in r.values() for x in s["load"]]

    print(f"\n{machine_line(machine)}; load at the end {machine['loadavg_end']}")
    print(f"grid-paper, seed 0, {len(rounds)} rounds, episodes {episodes}; load average "
          f"(1 min) during the runs {min(loads):.1f}-{max(loads):.1f}\n")  # fmt: skip
    print("| agents | run | ticks/s (median) | / plain (median; per round) | tick p50 | tick p99 "
          "| p99 / plain (median; per round) | CPU per tick | load (1 min) |")  # fmt: skip
    print("|---:|---|---:|---|---:|---:|---:|---:|---|")
    summary = {}
    for n in episodes:
        for label in rows:
            runs = [r[f"{label}/{n}"] for r in rounds]

            def med(f, runs=runs):
                vals = [f(s) for s in runs]
                vals = [v for v in vals if v is not None]
                return statistics.median(vals) if vals else None

            row = {
                "ticks_per_second": med(lambda s: s["ticks_per_second"]),
                "p50_us": med(lambda s: s["tick_latency_us"]["p50"]),
                "p99_us": med(lambda s: s["tick_latency_us"]["p99"]),
                "cpu_us_per_tick": med(lambda s: s["cpu_us_per_tick"]),
                "load": [
                    min(x for s in runs for x in s["load"]),
                    max(x for s in runs for x in s["load"]),
                ],
            }
            ratio = p99 = "-"
            if label != "plain":
                row["ticks_ratio"] = med(lambda s: s["ticks_ratio"])
                row["p99_ratio"] = med(lambda s: s["p99_ratio"])
                each = ", ".join(f"{s['ticks_ratio']:.2f}" for s in runs)
                ratio = f"**{row['ticks_ratio']:.2f}** ({each})"
                each = ", ".join(f"{s['p99_ratio']:.2f}" for s in runs)
                p99 = f"{row['p99_ratio']:.2f} ({each})"
            summary[f"{label}/{n}"] = row
            cpu = f"{row['cpu_us_per_tick']:,.0f} us" if row["cpu_us_per_tick"] else "-"
            print(f"| {n} | {label} | {row['ticks_per_second']:,.0f} | {ratio} | "
                  f"{row['p50_us']:,.0f} us | {row['p99_us']:,.0f} us | {p99} | {cpu} | "
                  f"{row['load'][0]:.1f}-{row['load'][1]:.1f} |")  # fmt: skip
    peers2 = summary.get("secure peers/2", {})
    if peers2:
        print(f"\ntargets, 2 agents: secure peers / plain ticks/s {peers2['ticks_ratio']:.2f} "
              f"(>= {TICKS_TARGET}: {'met' if peers2['ticks_ratio'] >= TICKS_TARGET else 'NOT met'}"
              f"), p99 {peers2['p99_ratio']:.2f} x plain (<= {P99_TARGET}: "
              f"{'met' if peers2['p99_ratio'] <= P99_TARGET else 'NOT met'})")  # fmt: skip
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="fewer episodes (a smoke run)")
    ap.add_argument(
        "--agents", type=int, action="append", choices=sorted(EPISODES),
        help="only these agent counts (repeatable; default 2 and 4)",
    )  # fmt: skip
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--table", type=Path, metavar="JSON", help="print the table of a saved run")
    args = ap.parse_args()
    if args.table is not None:
        saved = json.loads(args.table.read_text())
        episodes = {int(n): e for n, e in saved["episodes"].items()}
        table(saved["machine"], episodes, saved["rounds"])
        return
    episodes = QUICK_EPISODES if args.quick else EPISODES
    episodes = {n: e for n, e in episodes.items() if not args.agents or n in args.agents}
    machine = machine_info()
    rows = list(ROWS)
    rounds = []
    with tempfile.TemporaryDirectory(prefix="wolfpack-bench-secure-") as d:
        tmp = Path(d)
        specs = {n: spec_with_agents(SPEC, n, tmp) for n in episodes}
        for k in range(args.rounds):
            order = rows[k % len(rows) :] + rows[: k % len(rows)]
            got: dict[str, dict] = {}
            for n, eps in episodes.items():
                for label in order:
                    tag = f"{label.replace(' ', '-')}-{n}-{k}"
                    s = run_up(tmp, tag, specs[n], eps, ROWS[label])
                    start = run_up(tmp, tag + "-start", specs[n], 1, ROWS[label])
                    extra = s["ticks"] - start["ticks"]
                    s["cpu_us_per_tick"] = (
                        round(1e6 * (s["cpu_seconds"] - start["cpu_seconds"]) / extra, 1)
                        if extra > 0 else None
                    )  # fmt: skip
                    s["start"] = start
                    got[f"{label}/{n}"] = s
                    lat = s["tick_latency_us"]
                    print(f"round {k + 1} {n} agents {label:<15} {s['ticks_per_second']:>7,.0f} "
                          f"ticks/s  p50 {lat['p50']:>7} us  p99 {lat['p99']:>8} us  cpu/tick "
                          f"{s['cpu_us_per_tick']} us  load {s['load']}  resends {s['resends']}",
                          flush=True)  # fmt: skip
            for n in episodes:
                plain = got[f"plain/{n}"]
                for label in rows[1:]:
                    s = got[f"{label}/{n}"]
                    s["ticks_ratio"] = s["ticks_per_second"] / plain["ticks_per_second"]
                    s["p99_ratio"] = s["tick_latency_us"]["p99"] / plain["tick_latency_us"]["p99"]
            rounds.append(got)
    machine["loadavg_end"] = machine_info()["loadavg"]
    summary = table(machine, episodes, rounds)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {"machine": machine, "episodes": episodes, "summary": summary, "rounds": rounds},
            indent=2,
        )
        + "\n"
    )


if __name__ == "__main__":
    main()
