"""CPU per episode of in-process arena training, this checkout against another.

Each round trains ``arena-learn`` in one child process per checkout (``deploy.local.train_local``,
as ``wolfpack train --local`` does, no run directory: ``--episodes`` episodes, ``--seed``),
this checkout's and ``--baseline CHECKOUT``'s interleaved (the same venv; the checkout's
modules first on the path, its directory the working directory), the order swapped every
round so that a drift of the machine's load falls on both alike.  A child reports the CPU
time of the training alone (``time.process_time`` around ``train_local``: no imports, no
start-up), the environment steps, and digests of its snapshots (every robot's, after the
last episode) and of its episode records (greedy checks included); the table says whether
the two checkouts' digests agree, which is the point of a speed change.

    python bench/arena_train_cpu.py --baseline /tmp/arena-base [--rounds 3] [--episodes 3000]

The table goes to stdout, the data to ``bench/out/arena_train_cpu.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from _machine import machine_info, machine_line

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out" / "arena_train_cpu.json"

CHILD = """
import hashlib, json, sys, time
from pathlib import Path
from deploy.local import train_local
from deploy.spec import load_spec

spec = load_spec(Path("deploy/specs/{spec}.toml")).with_overrides(seed={seed}, episodes={episodes})
t0 = time.process_time()
run = train_local(spec)
cpu = time.process_time() - t0
snaps = hashlib.sha256(b"".join(r.snapshot() for r in run.robots)).hexdigest()
records = hashlib.sha256(json.dumps(run.records, sort_keys=True).encode()).hexdigest()
steps = sum(r["steps"] for r in run.records)
print(json.dumps({{"cpu_s": cpu, "steps": steps, "snapshots": snaps, "records": records}}))
"""


def one_run(checkout: Path, spec: str, seed: int, episodes: int) -> dict:
    code = CHILD.format(spec=spec, seed=seed, episodes=episodes)
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    out = subprocess.run([sys.executable, "-c", code], cwd=checkout, env=env, check=True,
                         capture_output=True, text=True)  # fmt: skip
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["ms_per_episode"] = 1000 * res["cpu_s"] / episodes
    res["us_per_step"] = 1e6 * res["cpu_s"] / res["steps"]
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", type=Path, required=True, help="a checkout to compare with")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--episodes", type=int, default=3000)
    p.add_argument("--seed", type=int, default=10)
    p.add_argument("--spec", default="arena-learn")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    m0 = machine_info()
    res: dict[str, list[dict]] = {"baseline": [], "this": []}
    loads = []
    pair = [("baseline", args.baseline.resolve()), ("this", ROOT)]
    for r in range(args.rounds):
        for which, checkout in pair if r % 2 == 0 else pair[::-1]:
            loads.append(round(os.getloadavg()[0], 2))
            x = one_run(checkout, args.spec, args.seed, args.episodes)
            res[which].append(x)
            print(f"round {r} {which}: {x['cpu_s']:.1f} s CPU, {x['ms_per_episode']:.2f} ms an "
                  f"episode, {x['us_per_step']:.1f} us a step ({x['steps']:,} steps)",
                  flush=True)  # fmt: skip
    m1 = machine_info()
    digests = {(x["snapshots"], x["records"]) for v in res.values() for x in v}
    ratios = [b["cpu_s"] / t["cpu_s"] for b, t in zip(res["baseline"], res["this"], strict=True)]
    print(f"{machine_line(m0)}; load at each run's start {loads}; "
          f"end load {' '.join(f'{x:.2f}' for x in m1['loadavg'])}")  # fmt: skip
    print(f"{args.spec}, seed {args.seed}, {args.episodes:,} episodes a run, {args.rounds} rounds")
    print("| checkout | CPU ms / episode (median) | per round | us / step | steps |")
    print("|---|---:|---|---:|---:|")
    for which, v in (("before (baseline)", res["baseline"]), ("after (this)", res["this"])):
        per = ", ".join(f"{x['ms_per_episode']:.2f}" for x in v)
        med = statistics.median(x["ms_per_episode"] for x in v)
        step = statistics.median(x["us_per_step"] for x in v)
        print(f"| {which} | {med:.2f} | {per} | {step:.1f} | {v[0]['steps']:,} |")
    print(f"speed-up (before / after CPU): **{statistics.median(ratios):.2f}x** (per round "
          f"{', '.join(f'{x:.2f}' for x in ratios)}); snapshots and records identical: "
          f"{len(digests) == 1}")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out = {"machine": m0, "end_load": m1["loadavg"], "loads": loads, "spec": args.spec,
           "seed": args.seed, "episodes": args.episodes, "ratios": ratios,
           "identical": len(digests) == 1, **res}  # fmt: skip
    args.out.write_text(json.dumps(out, indent=1))
    return 0 if len(digests) == 1 else 1


if __name__ == "__main__":
    sys.exit(main())
