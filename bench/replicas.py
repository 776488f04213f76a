"""Benchmark: replicated worlds ([world] replicas = R) over the bus against one process.

Run from the project root, in the project's virtualenv::

    python bench/replicas.py                      # both parts (about 10 minutes)
    python bench/replicas.py --part throughput --rounds 1 --quick

Two parts, every figure from runs of this invocation (the machine is shared and noisy):

* ``throughput``: environment steps per second of training, learning included, for the same
  spec and seed in one process (``wolfpack train --local``, the training loop's own
  seconds) and over the bus (``wolfpack up``: router, world, two agent processes; the world's
  serving seconds from its stats), with R = 1 and R = 32 (grid-paper, 100 and 640 episodes,
  evaluation off), and the arena with R = 1 and R = 32 (arena-paper, 4 and 64 episodes,
  300 steps at most).  The four runs of one world are shuffled within each round; ratios are
  taken per round, reported as their median.  Target: distributed R = 32 at least 0.5 x
  in-process R = 32.
* ``greedy``: wall-clock seconds until the run holds a delivering greedy policy, over the bus,
  grid-paper-trace with R = 1 and R = 32, over ``--seeds`` seeds.  Which episode that is comes
  from the same spec and seed trained in one process with a greedy check after every
  finished episode (the runs are byte-identical, so the distributed run holds the same
  policy when that episode ends); the seconds are from the launch of ``wolfpack up`` to the
  arrival of that episode's ``world/episode`` message at a client of the router (what a
  user watching the run sees), then the run is stopped.  Target: fewer seconds with R = 32
  than with R = 1 (median over the seeds).

The JSON goes to ``bench/out/replicas.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import zenoh
from _machine import machine_info, machine_line
from lockstep_bus import Spawner, wolfpack_argv

from bus.net import free_port, wait_for_port

ROOT = Path(__file__).resolve().parent.parent
SPECS = ROOT / "deploy" / "specs"
DEFAULT_OUT = ROOT / "bench" / "out" / "replicas.json"
R = 32
THROUGHPUT = {  # world -> (spec, {replicas: episodes}, extra [world] keys)
    "grid": ("grid-paper", {1: 100, R: 640}, {}),
    "arena": ("arena-paper", {1: 4, R: 64}, {"max_steps": 300}),
}
QUICK = {"grid": {1: 20, R: 128}, "arena": {1: 2, R: 32}}
GREEDY_EPISODES = {1: 100, R: 640}
TARGET_THROUGHPUT = 0.5


def write_spec(work: Path, base: str, replicas: int, episodes: int, evaluation: int,
               **world) -> Path:  # fmt: skip
    """A copy of a built-in spec with [world] replicas, episodes and evaluation set."""
    text = (SPECS / f"{base}.toml").read_text()
    for key, value in {"replicas": replicas, **world}.items():
        text, n = re.subn(rf"(?m)^{key} = \S+", f"{key} = {value}", text, count=1)
        if not n:
            text = text.replace("[world]\n", f"[world]\n{key} = {value}\n", 1)
    text = re.sub(r"(?m)^episodes = \d+", f"episodes = {episodes}", text, count=1)
    text = re.sub(r"(\[evaluation\][^\n]*\nevery = )\d+", rf"\g<1>{evaluation}", text, count=1)
    path = work / f"{base}-r{replicas}-e{episodes}-v{evaluation}.toml"
    path.write_text(text)
    return path


def child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


# -- throughput --------------------------------------------------------------------------------
def local_run(spec: Path, seed: int, work: Path, name: str) -> dict:
    argv = [*wolfpack_argv(), "train", "--local", "--spec", str(spec), "--seed", str(seed),
            "--run", name, "--runs-dir", str(work / "runs"), "--no-progress"]  # fmt: skip
    r = subprocess.run(argv, capture_output=True, text=True, env=child_env(), cwd=work)
    if r.returncode != 0:
        raise RuntimeError(f"train --local failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    report = json.loads((work / "runs" / name / "report.json").read_text())
    t = report["training"]
    return {"steps": t["steps"], "seconds": t["seconds"], "steps_per_second": t["steps_per_second"]}


def up_argv(spec: Path, seed: int, work: Path, name: str, port: int) -> list[str]:
    return [*wolfpack_argv(), "up", "--spec", str(spec), "--seed", str(seed), "--run", name,
            "--runs-dir", str(work / "runs"), "--listen", f"tcp/127.0.0.1:{port}",
            "--no-progress", "--no-approximator"]  # fmt: skip


def distributed_run(spec: Path, seed: int, work: Path, name: str) -> dict:
    r = subprocess.run(up_argv(spec, seed, work, name, free_port()), capture_output=True,
                       text=True, env=child_env(), cwd=work, start_new_session=True)  # fmt: skip
    if r.returncode != 0:
        raise RuntimeError(f"wolfpack up failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    run = work / "runs" / name
    world = json.loads((run / "world-0.stats.json").read_text())
    steps = sum(json.loads(line)["steps"] for line in (run / "episodes.jsonl").open())
    agents = [json.loads(p.read_text()) for p in sorted(run.glob("agent-*.stats.json"))]
    return {
        "steps": steps,
        "seconds": world["seconds"],
        "steps_per_second": steps / world["seconds"],
        "ticks_per_second": world["ticks_per_second"],
        "tick_p50_us": world["tick_latency_us"]["p50"],
        "agent_peak_rss_kib": max(a["peak_rss_kib"] for a in agents),
        "world_peak_rss_kib": world["peak_rss_kib"],
        "resends": world["resends"],
    }


def throughput(rounds: int, quick: bool, worlds: list[str], work: Path, rng: random.Random):
    results: list[dict] = []
    for rnd in range(rounds):
        row: dict = {}
        for world in worlds:
            base, episodes, extra = THROUGHPUT[world]
            if quick:
                episodes = QUICK[world]
            plan = [(where, n) for where in ("local", "bus") for n in (1, R)]
            rng.shuffle(plan)
            for where, n in plan:
                spec = write_spec(work, base, n, episodes[n], 0, **extra)
                name = f"{world}-{where}-r{n}-{rnd}"
                run = local_run if where == "local" else distributed_run
                res = run(spec, 0, work, name)
                row[f"{world}/{where}/{n}"] = res
                print(f"  round {rnd + 1}/{rounds} {world:5s} {where:5s} R={n:<2d} "
                      f"{res['steps']:8,d} steps in {res['seconds']:6.2f} s: "
                      f"{res['steps_per_second']:9,.0f} steps/s", flush=True)  # fmt: skip
        results.append(row)
    return results


def summarise_throughput(rounds: list[dict], worlds: list[str]) -> dict:
    out = {}
    for world in worlds:
        rows = {}
        for key in (f"{world}/{w}/{n}" for w in ("local", "bus") for n in (1, R)):
            runs = [r[key] for r in rounds]
            rows[key] = {
                "steps": runs[0]["steps"],
                "steps_per_second": statistics.median(r["steps_per_second"] for r in runs),
                **{k: max(r[k] for r in runs) for k in ("agent_peak_rss_kib",) if k in runs[0]},
            }

        def ratio(a: str, b: str, world: str = world) -> dict:
            per = [round(r[f"{world}/{a}"]["steps_per_second"]
                         / r[f"{world}/{b}"]["steps_per_second"], 3) for r in rounds]  # fmt: skip
            return {"median": statistics.median(per), "rounds": per}

        out[world] = {
            "rows": rows,
            "bus R/local R": ratio(f"bus/{R}", f"local/{R}"),
            "bus 1/local 1": ratio("bus/1", "local/1"),
            "bus R/bus 1": ratio(f"bus/{R}", "bus/1"),
            "bus R/local 1": ratio(f"bus/{R}", "local/1"),
        }
    return out


# -- time to a delivering greedy policy ---------------------------------------------------------
def first_delivering_episode(spec: Path, seed: int, work: Path, name: str) -> int | None:
    """Finished episodes after which the greedy joint policy first delivers (in-process run
    with a greedy check after every finished episode)."""
    argv = [*wolfpack_argv(), "train", "--local", "--spec", str(spec), "--seed", str(seed),
            "--run", name, "--runs-dir", str(work / "runs"), "--no-progress"]  # fmt: skip
    r = subprocess.run(argv, capture_output=True, text=True, env=child_env(), cwd=work)
    if r.returncode != 0:
        raise RuntimeError(f"train --local failed:\n{r.stderr[-2000:]}")
    lines = (work / "runs" / name / "episodes.jsonl").read_text().splitlines()
    for n, line in enumerate(lines, 1):
        if json.loads(line).get("greedy_delivered"):
            return n
    return None


def seconds_to_episode(spec: Path, seed: int, work: Path, name: str, target: int) -> float:
    """Seconds from launching ``wolfpack up`` until the ``target``-th ``world/episode``
    message arrives at a client of the run's router; the run is then stopped."""
    port = free_port()
    sp = Spawner(Path(tempfile.mkdtemp(prefix=f"{name}-", dir=work)))
    got = threading.Event()
    arrived: list[float] = []

    def on_episode(sample: zenoh.Sample) -> None:
        with_final = msgpack.unpackb(sample.payload.to_bytes())
        if with_final.get("kind") == "episode":
            arrived.append(time.perf_counter())
            if len(arrived) >= target:
                got.set()

    t0 = time.perf_counter()
    proc = sp.start("up", up_argv(spec, seed, work, name, port), env=child_env(),
                    start_new_session=True)  # fmt: skip
    try:
        wait_for_port(port, timeout=30, exited=proc.poll)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(conf) as z:
            z.declare_subscriber(f"wolfpack/{name}/world/episode", on_episode)
            while not got.wait(0.2):
                if proc.poll() is not None:
                    raise RuntimeError(f"up ended before episode {target}:\n{sp.tail('up')}")
            seconds = arrived[target - 1] - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: up stops its children cleanly
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        sp.stop_all(group=True)
    return seconds


def greedy(seeds: int, work: Path) -> list[dict]:
    out = []
    for seed in range(seeds):
        row = {"seed": seed}
        for n in (1, R):
            local = write_spec(work, "grid-paper-trace", n, GREEDY_EPISODES[n], 1)
            bus = write_spec(work, "grid-paper-trace", n, GREEDY_EPISODES[n], 0)
            e = first_delivering_episode(local, seed, work, f"greedy-local-r{n}-s{seed}")
            secs = None if e is None else seconds_to_episode(bus, seed, work, f"g-r{n}-s{seed}", e)
            row[n] = {"episode": e, "seconds": secs}
            shown = "never" if e is None else f"after episode {e}, {secs:.2f} s over the bus"
            print(f"  seed {seed} R={n:<2d}: greedy policy delivers {shown}", flush=True)
        out.append(row)
    return out


def summarise_greedy(rows: list[dict]) -> dict:
    out = {}
    for n in (1, R):
        secs = [r[n]["seconds"] for r in rows if r[n]["seconds"] is not None]
        eps = [r[n]["episode"] for r in rows if r[n]["episode"] is not None]
        out[n] = {
            "reached": f"{len(secs)}/{len(rows)}",
            "seconds_median": statistics.median(secs) if secs else None,
            "seconds_range": [min(secs), max(secs)] if secs else None,
            "episode_median": statistics.median(eps) if eps else None,
            "episode_range": [min(eps), max(eps)] if eps else None,
        }
    per_seed = [r[R]["seconds"] / r[1]["seconds"] for r in rows
                if r[1]["seconds"] and r[R]["seconds"]]  # fmt: skip
    out["ratio R/1 median"] = statistics.median(per_seed) if per_seed else None
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Replicated worlds over the bus against one process.")
    p.add_argument("--part", choices=["throughput", "greedy", "both"], default="both")
    p.add_argument("--rounds", type=int, default=3, help="throughput rounds")
    p.add_argument("--worlds", nargs="+", choices=sorted(THROUGHPUT), default=["grid", "arena"])
    p.add_argument("--seeds", type=int, default=10, help="greedy: seeds 0..N-1")
    p.add_argument("--quick", action="store_true", help="short throughput runs")
    p.add_argument("--seed", type=int, default=0, help="seed of the per-round shuffles")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    machine = machine_info()
    print(f"machine: {machine_line(machine)}", flush=True)
    work = Path(tempfile.mkdtemp(prefix="replicas-bench-"))
    out: dict = {"machine": machine, "settings": {k: str(v) for k, v in vars(args).items()}}
    loads = [machine["loadavg"]]
    t0 = time.perf_counter()
    try:
        if args.part in ("throughput", "both"):
            rounds = throughput(args.rounds, args.quick, args.worlds, work,
                                random.Random(args.seed))  # fmt: skip
            loads.append(machine_info()["loadavg"])
            out["throughput"] = {"rounds": rounds,
                                 "summary": summarise_throughput(rounds, args.worlds)}  # fmt: skip
        if args.part in ("greedy", "both"):
            rows = greedy(args.seeds, work)
            loads.append(machine_info()["loadavg"])
            out["greedy"] = {"seeds": rows, "summary": summarise_greedy(rows)}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out["loadavg"] = loads
    out["elapsed_seconds"] = round(time.perf_counter() - t0, 1)
    print()
    load1 = [x[0] for x in loads]
    print(f"({out['elapsed_seconds']:.0f} s; load average (1 min) {min(load1):.1f}-"
          f"{max(load1):.1f} on {machine['cores']} cores)")  # fmt: skip
    if "throughput" in out:
        print()
        print("| world | R | in one process, steps/s | over the bus, steps/s | bus / in-process "
              "(per round) | peak RSS of an agent |")  # fmt: skip
        print("|---|---:|---:|---:|---|---:|")
        for world, s in out["throughput"]["summary"].items():
            for n in (1, R):
                loc, bus = s["rows"][f"{world}/local/{n}"], s["rows"][f"{world}/bus/{n}"]
                r = s[f"bus {n}/local {n}"] if n == 1 else s["bus R/local R"]
                rss = bus.get("agent_peak_rss_kib")
                print(f"| {world} | {n} | {loc['steps_per_second']:,.0f} | "
                      f"{bus['steps_per_second']:,.0f} | {r['median']:.2f} "
                      f"({', '.join(f'{x:.2f}' for x in r['rounds'])}) | "
                      f"{rss / 1024:.1f} MiB |")  # fmt: skip
            v = s["bus R/local R"]["median"]
            print(f"{world}: bus R={R} / in-process R={R} = {v:.2f} (target >= "
                  f"{TARGET_THROUGHPUT}: {'MET' if v >= TARGET_THROUGHPUT else 'NOT MET'}); "
                  f"bus R={R} / bus R=1 = {s['bus R/bus 1']['median']:.1f}")  # fmt: skip
    if "greedy" in out:
        g = out["greedy"]["summary"]
        print()
        print("| R | greedy policy delivers after (episodes, median, range) | seconds over "
              "the bus (median, range) | seeds |")  # fmt: skip
        print("|---:|---|---|---:|")
        for n in (1, R):
            s = g[n]
            if s["seconds_median"] is None:
                print(f"| {n} | never | - | {s['reached']} |")
                continue
            print(f"| {n} | {s['episode_median']:g} ({s['episode_range'][0]}-"
                  f"{s['episode_range'][1]}) | {s['seconds_median']:.2f} "
                  f"({s['seconds_range'][0]:.2f}-{s['seconds_range'][1]:.2f}) | "
                  f"{s['reached']} |")  # fmt: skip
        a, b = g[1]["seconds_median"], g[R]["seconds_median"]
        if a and b:
            print(f"target: fewer seconds with R={R} than R=1: {b:.2f} vs {a:.2f} -> "
                  f"{'MET' if b < a else 'NOT MET'}")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2, default=str) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
