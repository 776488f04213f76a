"""Benchmark: the CPU a tick costs in our own code, without Zenoh, against another checkout.

Run from the project root, in the project's virtualenv::

    python bench/tick_path.py --baseline CHECKOUT            # 5 rounds, about 4 minutes
    python bench/tick_path.py --baseline CHECKOUT --rounds 1 --episodes 5

Two rows, each a child process per run (this file, ``--child``), run in this checkout and in
``CHECKOUT`` (a ``git worktree`` of another commit with its own ``.venv``; the child runs with
that checkout's interpreter and code) one after the other in every round, in an order that
alternates between rounds, so each round is a paired sample of the machine's state:

* ``bus path``: the world's ``world.server.ticks.TickDriver`` and every agent's
  ``agents.process.AgentProcess`` of the grid-paper spec, wired by in-memory queues in place
  of Zenoh (every put is handed to its receiver in order on one thread): each tick's
  ``obs`` encoded, decoded and answered by the policy, every ``act`` decoded and checked, the
  schedule advanced.  CPU microseconds a tick, split into the agents' handlers and the
  world's (each act's handling, the advance and the next tick's publish).
* ``in process``: ``deploy.local.run_episodes`` (``train --local``'s loop: Lockstep,
  ``play``, the policies, the robots) of the same spec; CPU microseconds a step.

Both children print the hash of the robots' snapshots: a row whose two checkouts learn
differently is flagged.  Reported per row: the median over rounds of each checkout's CPU and
the median of per-round ratios (baseline / this, above 1: this checkout is faster).  Machines
here are loaded; CPU time still grows with the load, so only ratios of one round compare.
The JSON goes to ``bench/out/tick_path.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

from _machine import machine_info, machine_line

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "bench" / "out" / "tick_path.json"


def _spec(agents: int, episodes: int, replicas: int):
    from deploy.spec import load_spec

    text = Path("deploy/specs/grid-paper.toml").read_text()
    text = re.sub(r"(?m)^agents = \S+", f"agents = {agents}", text)
    text = re.sub(r"(?m)^episodes = \S+", f"episodes = {episodes}", text)
    text = text.replace("[world]\n", f"[world]\nreplicas = {replicas}\n", 1)
    path = Path(tempfile.mkdtemp(prefix="tick-path-")) / "spec.toml"
    path.write_text(text)
    return load_spec(path)


def _digest(robots) -> str:
    return hashlib.sha256(b"".join(r.snapshot() for r in robots)).hexdigest()[:16]


def bus_path(agents: int, episodes: int, replicas: int) -> dict:
    """One run of the tick driver and the agent processes wired by queues."""
    import logging
    import threading

    from agents.process import AgentProcess
    from bus.drops import DropCounter
    from bus.keys import Keys
    from deploy.local import make_robots
    from world.episodes import Lockstep
    from world.server.ticks import TickDriver, WorldStats

    spec = _spec(agents, episodes, replicas)
    envs = spec.world.build_replicas(spec.world_seed())
    robots = make_robots(spec, envs[0].n_actions, envs[0].observation_space)
    inbox: deque = deque()

    class Pub:  # a publisher whose puts are delivered in order by the loop below
        def __init__(self, to: tuple) -> None:
            self.to = to

        def put(self, payload: bytes) -> None:
            inbox.append((self.to, payload))

    procs = {}
    for r in robots:
        a = AgentProcess(None, Keys("bench"), r, episodes=episodes, snapshot_every=10**9,
                         save_snapshot=lambda *_: None, replicas=replicas)  # fmt: skip
        a._act_pub, a._snapshot_pub = Pub(("world", r.agent_id)), Pub(("none", None))
        procs[r.agent_id] = a
    driver = TickDriver({i: Pub(("agent", i)) for i in procs}, list(procs), envs[0].n_actions,
                        threading.Lock(), DropCounter(logging.getLogger("bench")),
                        WorldStats())  # fmt: skip
    loop = Lockstep(envs, episodes, drain_every=spec.checkpoint_every)
    cpu = {"agents": 0.0, "world": 0.0}
    clock = time.process_time
    t0 = clock()
    driver.begin(loop, lambda ended: None)
    while inbox:
        (role, i), payload = inbox.popleft()
        c = clock()
        if role == "agent":
            procs[i]._handle(payload)
            cpu["agents"] += clock() - c
        elif role == "world":
            driver.on_act(i, payload)
            cpu["world"] += clock() - c
    total = clock() - t0
    for a in procs.values():
        a._writer.close()
    drops = sum(driver.drops.as_dict().values()) + sum(
        sum(a.drops.as_dict().values()) for a in procs.values()
    )
    if not loop.finished or drops:
        raise RuntimeError(f"the run did not finish cleanly: {drops} drops")
    return {
        "ticks": loop.tick,
        "us": total / loop.tick * 1e6,
        "agents_us": cpu["agents"] / loop.tick * 1e6,
        "world_us": cpu["world"] / loop.tick * 1e6,
        "snapshots": _digest(robots),
    }


def in_process(agents: int, episodes: int, replicas: int) -> dict:
    """One run of train --local's loop (no greedy checks, no run directory)."""
    from deploy.local import make_robots, run_episodes

    spec = _spec(agents, episodes, replicas)
    envs = spec.world.build_replicas(spec.world_seed())
    robots = make_robots(spec, envs[0].n_actions, envs[0].observation_space)
    steps: list[int] = []
    c = time.process_time()
    run_episodes(envs, robots, episodes, lambda s: steps.append(s.steps),
                 drain_every=spec.checkpoint_every)  # fmt: skip
    cpu = time.process_time() - c
    return {"ticks": sum(steps), "us": cpu / sum(steps) * 1e6, "snapshots": _digest(robots)}


ROWS = {"bus path": bus_path, "in process": in_process}


def run_child(checkout: Path, row: str, args) -> dict:
    job = json.dumps({"row": row, "agents": args.agents, "episodes": args.episodes,
                      "replicas": args.replicas})  # fmt: skip
    python = checkout / ".venv" / "bin" / "python"
    cmd = [str(python), str(Path(__file__).resolve()), "--child", job]
    proc = subprocess.run(cmd, cwd=checkout, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{row} in {checkout} failed ({proc.returncode}):\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="CPU per tick of the bus path (no Zenoh) and of train --local's loop, "
        "against another checkout, interleaved.",
        epilog="Run from the project root inside its virtualenv. Writes the JSON to --out.",
    )
    p.add_argument(
        "--baseline", type=Path, metavar="CHECKOUT", help="required: another checkout with its own "
        ".venv (a git worktree)",
    )  # fmt: skip
    p.add_argument("--rounds", type=int, default=5, help="rounds (default 5)")
    p.add_argument("--agents", type=int, default=2, help="robots of the grid (default 2)")
    p.add_argument("--episodes", type=int, default=30, help="episodes a run (default 30)")
    p.add_argument("--replicas", type=int, default=1, help="lanes of a tick (default 1)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output path")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        job = json.loads(args.child)
        print(json.dumps(ROWS[job["row"]](job["agents"], job["episodes"], job["replicas"])))
        return 0
    if args.baseline is None:
        p.error("--baseline CHECKOUT is required")
    machine = machine_info()
    print(f"machine: {machine_line(machine)}", flush=True)
    checkouts = {"this": ROOT, "baseline": args.baseline.resolve()}
    rounds, loads = [], [machine["loadavg"]]
    t0 = time.perf_counter()
    for rnd in range(args.rounds):
        results: dict = {}
        for row in ROWS:
            order = ["this", "baseline"] if rnd % 2 == 0 else ["baseline", "this"]
            for who in order:
                res = results.setdefault(row, {})[who] = run_child(checkouts[who], row, args)
                print(f"  round {rnd + 1}/{args.rounds} {row:10s} {who:8s} "
                      f"{res['us']:8.1f} us a tick ({res['ticks']} ticks)", flush=True)  # fmt: skip
        rounds.append(results)
        loads.append(machine_info()["loadavg"])
    summary = {}
    for row in ROWS:
        this = [r[row]["this"] for r in rounds]
        base = [r[row]["baseline"] for r in rounds]
        ratios = [b["us"] / t["us"] for t, b in zip(this, base, strict=True)]
        summary[row] = {
            "this_us": round(statistics.median(r["us"] for r in this), 1),
            "baseline_us": round(statistics.median(r["us"] for r in base), 1),
            "baseline/this": round(statistics.median(ratios), 3),
            "rounds": [round(x, 3) for x in ratios],
            "same_snapshots": all(
                t["snapshots"] == b["snapshots"] for t, b in zip(this, base, strict=True)
            ),
        }
        if row == "bus path":
            for part in ("agents_us", "world_us"):
                summary[row][part] = {
                    "this": round(statistics.median(r[part] for r in this), 1),
                    "baseline": round(statistics.median(r[part] for r in base), 1),
                }
    load1 = [x[0] for x in loads]
    print(f"\n{args.agents} agents, {args.replicas} lane(s), {args.episodes} episodes a run, "
          f"{args.rounds} rounds ({time.perf_counter() - t0:.0f} s); load average (1 min) "
          f"{min(load1):.1f}-{max(load1):.1f} on {machine['cores']} cores\n")  # fmt: skip
    print("| row | this checkout us | baseline us | baseline / this (rounds) | same snapshots |")
    print("|---|---:|---:|---|---|")
    for row, s in summary.items():
        per_round = ", ".join(f"{x:.2f}" for x in s["rounds"])
        print(f"| {row} | {s['this_us']:.1f} | {s['baseline_us']:.1f} | {s['baseline/this']:.2f} "
              f"({per_round}) | {s['same_snapshots']} |")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out = {"machine": machine, "loadavg": loads, "settings": {**vars(args), "out": str(args.out),
           "baseline": str(args.baseline)}, "rounds": rounds, "summary": summary}  # fmt: skip
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
