"""Benchmark: what a Rerun viewer costs a run, and what it costs itself.

Run from the project root, in the project's virtualenv::

    python bench/viewer_overhead.py              # 3 rounds of 2,000-episode runs, ~12 min
    python bench/viewer_overhead.py --quick      # 1 round of 300 episodes
    python bench/viewer_overhead.py --up --episodes 400 --baseline /tmp/viewer-base

``--up``: each round runs ``wolfpack up`` and ``wolfpack up --viewer`` (the whole run as a
user starts it: router, world, agents, approximator, and the viewer recording
``runs/<name>/run.rrd``), the ratio of their ticks/s per round; with ``--baseline
CHECKOUT`` the same two runs of another checkout's code (its own ``.venv``, e.g. a ``git
worktree`` of main, run with that checkout as PYTHONPATH and working directory) in the same
rounds, the four runs of a round in an order shuffled per round.  The load average at the
start of every run is kept and shown (other work on the machine moves ticks/s far more
than a viewer does).

Every round runs the same 2-agent run (``deploy/specs/grid-paper.toml``, 2,000 episodes,
seed 0; router, world and two agents as separate processes on this machine, as ``wolfpack
up`` starts them) under each condition, in an order that rotates between rounds:

* ``alone``: no viewer;
* ``viewer``: ``wolfpack viewer --save FILE.rrd`` attached before the first tick (the file
  sink; what ``wolfpack up --viewer`` does);
* ``stopped``: the same viewer, SIGSTOPped once a quarter of the episodes are done and
  never resumed;
* ``killed``: the same viewer, SIGKILLed at the same point;
* ``naive stopped``: a bare Zenoh subscriber of ``wolfpack/<run>/**`` (what a viewer that
  subscribed to everything would be: the BLOCK ``obs``, ``act`` and ``episode`` included),
  client mode with Zenoh's default lease and shared memory off (as on another host),
  SIGSTOPped at the same point.  The design the viewer avoids, for comparison.

Measured from the run directory: the world's ticks/s over its ticks (``world-0.stats.json``,
startup excluded), its worst tick latency and resends; the ratio to ``alone`` of the same
round; and the viewer's own CPU seconds and peak RSS (its ``viewer-<id>.stats.json``) and
ticks drawn and missed.  Every run's final snapshots must equal ``alone``'s (a viewer never
changes a run).  Target (issue 7): ticks/s with a viewer attached >= 0.9 of without, same
bench run.  The table goes to stdout, the data to ``bench/out/viewer_overhead.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import machine_info, machine_line

from bus.net import free_port, wait_for_port

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "deploy" / "specs" / "grid-paper.toml"
OUT = ROOT / "bench" / "out" / "viewer_overhead.json"
CONDITIONS = ("alone", "viewer", "stopped", "killed", "naive stopped")
TARGET = 0.9

NAIVE = """
import json, sys, time, zenoh
endpoint, key = sys.argv[1:]
c = zenoh.Config()
c.insert_json5("mode", '"client"')
c.insert_json5("connect/endpoints", json.dumps([endpoint]))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("transport/shared_memory/enabled", "false")
with zenoh.open(c) as s:
    s.declare_subscriber(key, lambda sample: None)
    print("ready", flush=True)
    while True:
        time.sleep(1)
"""


def wolfpack(*args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", "--log-level", "WARNING", *args]


def episodes_done(run_dir: Path) -> int:
    try:
        with (run_dir / "episodes.jsonl").open() as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def one_run(condition: str, episodes: int, work: Path, index: int) -> dict:
    run = f"bench-{index}"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    devnull = subprocess.DEVNULL
    procs: list[subprocess.Popen] = []

    def start(argv, **kw) -> subprocess.Popen:
        p = subprocess.Popen(argv, cwd=ROOT, env=env, stdin=devnull, **kw)
        procs.append(p)
        return p

    common = ["--run", run, "--runs-dir", str(work), "--connect", endpoint]
    viewer = None
    try:
        start(wolfpack("router", "--listen", endpoint), stdout=devnull, stderr=devnull)
        wait_for_port(port, timeout=20)
        if condition in ("viewer", "stopped", "killed"):
            viewer = start(
                wolfpack(
                    "viewer",
                    *common,
                    "--id",
                    "0",
                    "--save",
                    str(work / f"{run}.rrd"),
                    "--exit-at-end",
                ),
                stdout=devnull,
                stderr=devnull,
            )
            wait_token(endpoint, f"wolfpack/{run}/alive/viewer/0")
        elif condition == "naive stopped":
            viewer = start(
                [sys.executable, "-c", NAIVE, endpoint, f"wolfpack/{run}/**"],
                stdout=subprocess.PIPE,
                stderr=devnull,
                text=True,
            )
            viewer.stdout.readline()
        t0 = time.monotonic()
        world = start(
            wolfpack("world", "--spec", str(SPEC), "--episodes", str(episodes), *common),
            stdout=devnull,
            stderr=devnull,
        )
        agents = [
            start(wolfpack("agent", "--id", str(i), *common), stdout=devnull, stderr=devnull)
            for i in (0, 1)
        ]
        signalled = condition not in ("stopped", "killed", "naive stopped")
        while world.poll() is None:
            if not signalled and episodes_done(work / run) >= episodes // 4:
                sig = signal.SIGKILL if condition == "killed" else signal.SIGSTOP
                os.kill(viewer.pid, sig)
                signalled = True
            time.sleep(0.05)
        codes = [world.returncode] + [a.wait(60) for a in agents]
        wall = time.monotonic() - t0
        if viewer is not None and condition == "viewer":
            viewer.wait(60)  # it exits by itself at the end of the run
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
                p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    run_dir = work / run
    stats = json.loads((run_dir / "world-0.stats.json").read_text())
    row = {
        "condition": condition,
        "exit_codes": codes,
        "ticks": stats["ticks"],
        "ticks_per_second": stats["ticks_per_second"],
        "tick_p99_us": stats["tick_latency_us"]["p99"],
        "tick_max_us": stats["tick_latency_us"]["max"],
        "resends": stats["resends"],
        "wall_s": round(wall, 1),
        "snapshots": [
            hashlib.sha256((run_dir / f"agent-{i}" / "snapshot.msgpack").read_bytes()).hexdigest()
            for i in (0, 1)
        ],
    }
    vstats = run_dir / "viewer-0.stats.json"
    if condition == "viewer" and vstats.is_file():
        v = json.loads(vstats.read_text())
        row["viewer"] = {
            k: v[k]
            for k in (
                "cpu_seconds",
                "peak_rss_kib",
                "ticks",
                "missed",
                "seconds",
                "episodes",
                "snapshots",
            )
        }
        rrd = work / f"{run}.rrd"
        row["viewer"]["rrd_bytes"] = rrd.stat().st_size if rrd.is_file() else None
    return row


def up_run(viewer: bool, episodes: int, work: Path, index: int, checkout: Path | None) -> dict:
    """One ``wolfpack up`` (``--viewer``) of grid-paper, seed 0: the world's ticks/s, and the
    viewer's stats (every tick drawn?)."""
    run = f"up-{index}"
    code = checkout or ROOT
    python = code / ".venv" / "bin" / "python"
    argv = [str(python if python.exists() else sys.executable), "-m", "deploy.cli",
            "--log-level", "WARNING", "up", "--spec", str(SPEC), "--episodes", str(episodes),
            "--seed", "0", "--run", run, "--runs-dir", str(work), "--listen",
            f"tcp/127.0.0.1:{free_port()}", "--no-progress"]  # fmt: skip
    argv += ["--viewer"] if viewer else []
    env = dict(os.environ, PYTHONPATH=str(code), PYTHONUNBUFFERED="1")
    load = [round(x, 2) for x in os.getloadavg()]
    t0 = time.monotonic()
    r = subprocess.run(argv, cwd=code, env=env, stdin=subprocess.DEVNULL,
                       capture_output=True, text=True, timeout=1800)  # fmt: skip
    wall = time.monotonic() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {r.returncode}:\n{r.stderr[-2000:]}")
    run_dir = work / run
    stats = json.loads((run_dir / "world-0.stats.json").read_text())
    row = {
        "checkout": "baseline" if checkout else "this",
        "condition": "up --viewer" if viewer else "up",
        "load_at_start": load,
        "ticks": stats["ticks"],
        "ticks_per_second": stats["ticks_per_second"],
        "tick_max_us": stats["tick_latency_us"]["max"],
        "resends": stats["resends"],
        "wall_s": round(wall, 1),
        "snapshots": [
            hashlib.sha256((run_dir / f"agent-{i}" / "snapshot.msgpack").read_bytes()).hexdigest()
            for i in (0, 1)
        ],
    }
    if viewer:
        v = json.loads((run_dir / "viewer-0.stats.json").read_text())
        row["viewer"] = {k: v[k] for k in ("cpu_seconds", "peak_rss_kib", "ticks", "missed")}
    return row


def up_rounds(args) -> int:
    """``--up``: ``wolfpack up`` with and without ``--viewer``, this checkout's code and
    (``--baseline``) another's, in interleaved rounds."""
    machine = machine_info()
    plan = [(c, v) for c in ([None, args.baseline] if args.baseline else [None])
            for v in (False, True)]  # fmt: skip
    rng = random.Random(0)
    rows, index = [], 0
    with tempfile.TemporaryDirectory(prefix="wolfpack-viewer-up-") as tmp:
        for r in range(args.rounds):
            order = plan[:]
            rng.shuffle(order)
            for checkout, viewer in order:
                index += 1
                row = up_run(viewer, args.episodes, Path(tmp), index, checkout)
                row["round"] = r
                rows.append(row)
                v = row.get("viewer")
                print(
                    f"round {r} {row['checkout']:>8} {row['condition']:>11}: "
                    f"{row['ticks_per_second']:,.0f} ticks/s, load {row['load_at_start'][0]:.1f}"
                    + (f", viewer {v['ticks']:,} ticks, {v['missed']} missed, "
                       f"{v['cpu_seconds']:.1f} s CPU" if v else ""),
                    flush=True,
                )  # fmt: skip
    machine["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    print(f"\nwolfpack up --viewer / wolfpack up, {args.rounds} rounds of {args.episodes} "
          f"grid-paper episodes (seed 0), interleaved")  # fmt: skip
    print(f"machine: {machine_line(machine)}; load at the end "
          f"{' '.join(str(x) for x in machine['loadavg_end'])}")  # fmt: skip
    print(up_table(rows))
    same = len({tuple(r["snapshots"]) for r in rows}) == 1
    print(f"final snapshots equal in every run: {same}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": machine, "rows": rows}, indent=2) + "\n")
    return 0


def up_table(rows: list[dict]) -> str:
    lines = [
        "| code | up ticks/s (median) | up --viewer ticks/s (median) | up --viewer / up, per "
        "round | **median** | load at the starts | viewer CPU s (median) | ticks missed |",
        "|---|---:|---:|---|---:|---|---:|---:|",
    ]
    for name in ("this", "baseline"):
        mine = [r for r in rows if r["checkout"] == name]
        if not mine:
            continue
        by = {(r["round"], r["condition"]): r for r in mine}
        rounds = sorted({r["round"] for r in mine})
        ratios = [by[k, "up --viewer"]["ticks_per_second"] / by[k, "up"]["ticks_per_second"]
                  for k in rounds]  # fmt: skip
        plain = [r["ticks_per_second"] for r in mine if r["condition"] == "up"]
        seen = [r["ticks_per_second"] for r in mine if r["condition"] == "up --viewer"]
        loads = [r["load_at_start"][0] for r in mine]
        cpu = [r["viewer"]["cpu_seconds"] for r in mine if "viewer" in r]
        label = "this branch" if name == "this" else "baseline (main)"
        lines.append(
            f"| {label} | {statistics.median(plain):,.0f} | {statistics.median(seen):,.0f} | "
            f"{', '.join(f'{x:.2f}' for x in ratios)} | **{statistics.median(ratios):.2f}** | "
            f"{min(loads):.1f}-{max(loads):.1f} | {statistics.median(cpu):.1f} | "
            f"{sum(r['viewer']['missed'] for r in mine if 'viewer' in r)} |"
        )
    return "\n".join(lines)


def wait_token(endpoint: str, key: str, timeout: float = 60) -> None:
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    deadline = time.monotonic() + timeout
    with zenoh.open(c) as s:
        while time.monotonic() < deadline:
            if any(r.ok is not None for r in s.liveliness().get(key, timeout=1.0)):
                return
            time.sleep(0.2)
    raise RuntimeError(f"no {key} after {timeout}s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--quick", action="store_true", help="one round of 300 episodes")
    ap.add_argument(
        "--conditions",
        default=",".join(CONDITIONS),
        help=f"comma-separated subset of {', '.join(CONDITIONS)} (alone is always run)",
    )
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--up", action="store_true",
                    help="wolfpack up and up --viewer in each round (module doc)")  # fmt: skip
    ap.add_argument("--baseline", type=Path, metavar="CHECKOUT",
                    help="with --up: also another checkout's code in every round")  # fmt: skip
    args = ap.parse_args()
    if args.up:
        if args.quick:
            args.rounds, args.episodes = 1, 300
        return up_rounds(args)
    if args.quick:
        args.rounds, args.episodes = 1, 300
    chosen = tuple(c for c in CONDITIONS if c == "alone" or c in args.conditions.split(","))
    machine = machine_info()
    rows = []
    index = 0
    with tempfile.TemporaryDirectory(prefix="wolfpack-viewer-bench-") as tmp:
        for r in range(args.rounds):
            order = chosen[r % len(chosen) :] + chosen[: r % len(chosen)]
            for cond in order:
                index += 1
                row = one_run(cond, args.episodes, Path(tmp), index)
                row["round"] = r
                rows.append(row)
                print(
                    f"round {r} {cond:>14}: {row['ticks_per_second']:,.0f} ticks/s, "
                    f"max tick {row['tick_max_us'] / 1000:.0f} ms, {row['resends']} resends, "
                    f"exit {row['exit_codes']}",
                    flush=True,
                )
    machine["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    report(rows, machine, args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": machine, "rows": rows}, indent=2) + "\n")
    return 0


def report(rows: list[dict], machine: dict, args) -> None:
    alone = {r["round"]: r for r in rows if r["condition"] == "alone"}
    same = all(r["snapshots"] == alone[r["round"]]["snapshots"] for r in rows)
    print(
        f"\nviewer overhead, {args.rounds} rounds of {args.episodes} episodes "
        f"(grid-paper, 2 agents, seed 0)"
    )
    print(
        f"machine: {machine_line(machine)}; load at the end "
        f"{' '.join(str(x) for x in machine['loadavg_end'])}"
    )
    print("| condition | ticks/s (median, range) | vs alone, per round | worst tick | resends |")
    print("|---|---:|---|---:|---:|")
    for cond in CONDITIONS:
        rs = [r for r in rows if r["condition"] == cond]
        if not rs:
            continue
        tps = [r["ticks_per_second"] for r in rs]
        ratios = [r["ticks_per_second"] / alone[r["round"]]["ticks_per_second"] for r in rs]
        worst = max(r["tick_max_us"] for r in rs) / 1000
        print(
            f"| {cond} | {statistics.median(tps):,.0f} ({min(tps):,.0f}-{max(tps):,.0f}) | "
            f"{statistics.median(ratios):.2f} ({', '.join(f'{x:.2f}' for x in ratios)}) | "
            f"{worst:,.0f} ms | {sum(r['resends'] for r in rs)} |"
        )
    vs = [r["viewer"] for r in rows if "viewer" in r]
    if vs:
        cpu = [v["cpu_seconds"] for v in vs]
        share = [v["cpu_seconds"] / v["seconds"] for v in vs]
        rss = [v["peak_rss_kib"] / 1024 for v in vs]
        print(
            f"\nviewer (file sink): CPU {statistics.median(cpu):.1f} s over the run "
            f"({statistics.median(share):.0%} of one core; {min(cpu):.1f}-{max(cpu):.1f} s), "
            f"peak RSS {statistics.median(rss):.0f} MiB (max {max(rss):.0f}), "
            f"ticks drawn {vs[0]['ticks']:,} ({vs[0]['missed']} missed), "
            f"recording {vs[0]['rrd_bytes'] / 2**20:.1f} MiB"
        )
    ratio = statistics.median(
        r["ticks_per_second"] / alone[r["round"]]["ticks_per_second"]
        for r in rows
        if r["condition"] == "viewer"
    )
    print(
        f"target: ticks/s with a viewer >= {TARGET} of without: "
        f"{'met' if ratio >= TARGET else 'MISSED'} ({ratio:.2f}); "
        f"final snapshots equal in every run: {same}; "
        f"every exit code 0: {all(set(r['exit_codes']) == {0} for r in rows)}"
    )


if __name__ == "__main__":
    sys.exit(main())
