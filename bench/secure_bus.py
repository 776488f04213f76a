"""Benchmark: ticks/s of a secure run (``wolfpack up --secure``) against the plain run.

Run from the project root, in the project's virtualenv::

    python bench/secure_bus.py                 # 3 rounds of 100 episodes each way
    python bench/secure_bus.py --rounds 1 --episodes 30

Both are real ``wolfpack up`` runs of ``grid-paper`` with the same seed (so the same ticks);
the figures come from each run directory's ``world-0.stats.json``.  Plain: world and agents
are Zenoh peers of a TCP router and link directly.  Secure: every process is a client of
the router over mutual TLS, and the router checks every message against the access rules
(``deploy/certs.py``), so it pays for TLS, for the extra hop through the router and for the
rule checks together.  Plain and secure alternate within each round (the order flips every
round); the ratio secure/plain is taken per round and its median reported.  The table goes to
stdout, the data to ``bench/out/secure_bus.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import machine_info, machine_line

from bus.net import free_port

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "bench" / "out" / "secure_bus.json"


def run_up(tmp: Path, name: str, episodes: int, secure: bool) -> dict:
    argv = [sys.executable, "-m", "deploy.cli", "--log-level", "WARNING", "up", "--spec",
            "grid-paper", "--episodes", str(episodes), "--seed", "0", "--run", name,
            "--runs-dir", str(tmp), "--listen", f"tcp/127.0.0.1:{free_port()}",
            "--no-progress", "--child-log-level", "WARNING"]  # fmt: skip
    if secure:
        argv.append("--secure")
    t0 = time.perf_counter()
    r = subprocess.run(argv, cwd=tmp, capture_output=True, text=True, timeout=900,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})  # fmt: skip
    if r.returncode != 0:
        raise SystemExit(f"{name} failed:\n{r.stdout}\n{r.stderr}")
    stats = json.loads((tmp / name / "world-0.stats.json").read_text())
    stats["wall_seconds"] = round(time.perf_counter() - t0, 2)
    return stats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    machine = machine_info()
    rounds = []
    with tempfile.TemporaryDirectory(prefix="wolfpack-bench-secure-") as d:
        tmp = Path(d)
        for k in range(args.rounds):
            order = (False, True) if k % 2 == 0 else (True, False)
            got = {}
            for secure in order:
                label = "secure" if secure else "plain"
                got[label] = run_up(tmp, f"{label}-{k}", args.episodes, secure)
                s = got[label]
                print(f"round {k + 1} {label:<6} {s['ticks_per_second']:>8,.0f} ticks/s  "
                      f"p50 {s['tick_latency_us']['p50']} us  p99 {s['tick_latency_us']['p99']} "
                      f"us  resends {s['resends']}", flush=True)  # fmt: skip
            got["ratio"] = got["secure"]["ticks_per_second"] / got["plain"]["ticks_per_second"]
            rounds.append(got)
    machine["loadavg_end"] = machine_info()["loadavg"]

    def med(label, f):
        return statistics.median(f(r[label]) for r in rounds)

    print(f"\n{machine_line(machine)}; load at the end {machine['loadavg_end']}")
    print(f"grid-paper, seed 0, {args.episodes} episodes, {args.rounds} rounds\n")
    print("| run | ticks/s (median) | tick p50 | tick p99 | secure / plain (per round) |")
    print("|---|---:|---:|---:|---|")
    for label in ("plain", "secure"):
        ratios = ", ".join(f"{r['ratio']:.2f}" for r in rounds)
        cell = f"**{statistics.median(r['ratio'] for r in rounds):.2f}** ({ratios})"
        print(f"| {label} | {med(label, lambda s: s['ticks_per_second']):,.0f} | "
              f"{med(label, lambda s: s['tick_latency_us']['p50']):.0f} us | "
              f"{med(label, lambda s: s['tick_latency_us']['p99']):.0f} us | "
              f"{cell if label == 'secure' else '-'} |")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": machine, "rounds": rounds}, indent=2) + "\n")


if __name__ == "__main__":
    main()
