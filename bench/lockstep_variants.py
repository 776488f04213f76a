"""Benchmark: which bare zenoh-python lockstep is fastest here (the table of what was tried).

Run from the project root, in the project's virtualenv::

    python bench/lockstep_variants.py                    # every variant, 5 rounds (~6 min)
    python bench/lockstep_variants.py --rounds 1 --seconds 2 --only direct-default

Every variant is ``bench/_lockstep_probe.py`` (one world, n agents, raw payloads of our
messages' sizes, no learning, no msgpack) with one choice changed from the reference: how
the processes are linked (``router``: peers of a router, which gossip direct links;
``client``: clients of a router, two hops; ``direct``: no router, agents connect to the
world, which listens), how messages are received (``default`` Python callbacks,
``inline`` callbacks on Zenoh's own thread, a ``channel`` drained by our thread),
``express``, congestion control, whether ``world/state`` is published, the GIL switch
interval, the cyclic GC.  Every variant here could run across hosts (it only uses TCP
endpoints a robot could dial).  Variants run in a shuffled order in every round (seeded),
so each round is a paired sample of the machine's state; reported: medians over rounds of
ticks/s, tick p50/p99/max, and the median of per-round ratios to the reference variant
(``router``, default callbacks, express, BLOCK, with ``world/state``: the structure of
``wolfpack up``).  The JSON goes to ``bench/out/lockstep_variants.json``.
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _machine import machine_info, machine_line
from lockstep_bus import run_probe

from _lockstep_probe import VARIANTS

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "bench" / "out" / "lockstep_variants.json"


def run_variant(name: str, n: int, seconds: float, warmup: int, work: Path) -> dict:
    return run_probe(name, n, seconds, warmup, work)


def summarise(rounds: list[dict], reference: str) -> list[dict]:
    names = list(rounds[0]["results"])
    rows = []
    for name in names:
        runs = [r["results"][name] for r in rounds]
        ratios = [
            r["results"][name]["ticks_per_second"] / r["results"][reference]["ticks_per_second"]
            for r in rounds
        ]
        rows.append(
            {
                "variant": name,
                "settings": runs[0]["settings"],
                "ticks_per_second": statistics.median(x["ticks_per_second"] for x in runs),
                "p50_us": statistics.median(x["p50_us"] for x in runs),
                "p99_us": statistics.median(x["p99_us"] for x in runs),
                "max_us": statistics.median(x["max_us"] for x in runs),
                "mean_us": statistics.median(x["mean_us"] for x in runs),
                "stalls_per_s": statistics.median(x["stalls"] / x["seconds"] for x in runs),
                "ratio": round(statistics.median(ratios), 3),
                "ratios": [round(x, 3) for x in ratios],
            }
        )
    return sorted(rows, key=lambda r: -r["ratio"])


def format_table(rows: list[dict]) -> str:
    out = [
        "| variant | topology | callback | express | cc | state | ticks/s | p50 us | p99 us "
        "| max us | mean us | stalls >5 ms /s | vs same-as-up |",
        "|" + "---|" * 13,
    ]
    for r in rows:
        s = r["settings"]
        extra = []
        if s["switch_interval"]:
            extra.append(f"switch {s['switch_interval'] * 1e3:g} ms")
        if s["gc"] != "on":
            extra.append(f"gc {s['gc']}")
        name = r["variant"] + (f" ({', '.join(extra)})" if extra else "")
        out.append(
            f"| {name} | {s['topology']} | {s['callback']} | {'yes' if s['express'] else 'no'} "
            f"| {s['congestion']} | {'yes' if s['state'] else 'no'} "
            f"| {r['ticks_per_second']:,.0f} | {r['p50_us']:,.0f} | {r['p99_us']:,.0f} "
            f"| {r['max_us']:,.0f} | {r['mean_us']:,.0f} | {r['stalls_per_s']:.1f} "
            f"| {r['ratio']:.2f} |"
        )
    return "\n".join(out)


def _terminated(signum, frame) -> None:
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Bare zenoh-python lockstep variants, interleaved.")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--seconds", type=float, default=3.0, help="timed phase of each run")
    p.add_argument("--warmup", type=int, default=300)
    p.add_argument("--agents", type=int, default=2)
    p.add_argument("--only", nargs="+", choices=sorted(VARIANTS), help="a subset of variants")
    p.add_argument("--seed", type=int, default=0, help="seed of the per-round shuffles")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, _terminated)
    names = list(args.only or VARIANTS)
    if "same-as-up" not in names:
        names.insert(0, "same-as-up")
    machine = machine_info()
    print(f"machine: {machine_line(machine)}", flush=True)
    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="lockstep-variants-"))
    rounds = []
    t0 = time.perf_counter()
    try:
        for rnd in range(args.rounds):
            order = names[:]
            rng.shuffle(order)
            results = {}
            for name in order:
                res = run_variant(name, args.agents, args.seconds, args.warmup, work)
                results[name] = res
                print(
                    f"  round {rnd + 1}/{args.rounds} {name:20s} {res['ticks_per_second']:7,.0f} "
                    f"ticks/s  p50 {res['p50_us']:6,.0f}  p99 {res['p99_us']:7,.0f}  max "
                    f"{res['max_us']:8,.0f} us  stalls {res['stalls']}",
                    flush=True,
                )
            rounds.append({"round": rnd, "order": order, "results": results})
    finally:
        shutil.rmtree(work, ignore_errors=True)
    rows = summarise(rounds, "same-as-up")
    end = machine_info()["loadavg"]
    print()
    took = time.perf_counter() - t0
    print(f"{args.agents} agents, {args.rounds} rounds of {args.seconds:g} s per variant "
          f"({took:.0f} s); load before {machine['loadavg']}, after {end}")  # fmt: skip
    print()
    print(format_table(rows))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out = {"machine": machine, "load_after": end, "settings": vars(args) | {"out": str(args.out)},
           "rounds": rounds, "summary": rows}  # fmt: skip
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
