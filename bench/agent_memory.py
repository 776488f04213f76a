"""Benchmark: peak memory of every process of a run, clean and under a flood of bad input.

Run from the project root, in the project's virtualenv::

    python bench/agent_memory.py            # about 2 minutes

Runs of ``wolfpack up`` (router, world, approximator, agents): the grid with 2 and 4 agents,
the grid with 32 replicas, the arena, and the 2-agent grid while a client of the router
floods every key with bad messages (random bytes, wrong versions, out-of-range values,
payloads of 100-200 KB: at least 5,000 of them, as the fuzzing test does).  Reported: each
process's peak RSS (``VmHWM``, from the stats file it leaves), and where an agent's resident
memory is at the end of the flooded run (``/proc/<pid>/smaps``, grouped by mapping).
Target: every agent under 150 MB (10^6 bytes) in every run.  The JSON goes to
``bench/out/agent_memory.json``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import psutil
import zenoh
from _machine import machine_info, machine_line
from lockstep_bus import wolfpack_argv

from bus.net import free_port, wait_for_port

ROOT = Path(__file__).resolve().parent.parent
SPECS = ROOT / "deploy" / "specs"
DEFAULT_OUT = ROOT / "bench" / "out" / "agent_memory.json"
TARGET_BYTES = 150 * 10**6
RUNS = {  # name -> (spec, episodes, [world] keys, flood)
    "grid, 2 agents": ("grid-paper", 100, {}, False),
    "grid, 4 agents": ("grid-paper", 30, {"agents": 4}, False),
    "grid, 2 agents, 32 replicas": ("grid-paper", 640, {"replicas": 32}, False),
    "arena, 2 agents": ("arena-paper", 20, {"max_steps": 300}, False),
    "grid, 2 agents, flooded": ("grid-paper", 100, {}, True),
}


def write_spec(work: Path, base: str, world: dict) -> Path:
    text = (SPECS / f"{base}.toml").read_text()
    for key, value in world.items():
        text, n = re.subn(rf"(?m)^{key} = \S+", f"{key} = {value}", text, count=1)
        if not n:
            text = text.replace("[world]\n", f"[world]\n{key} = {value}\n", 1)
    path = work / f"{base}-{'-'.join(f'{k}{v}' for k, v in world.items()) or 'plain'}.toml"
    path.write_text(text)
    return path


def bad_messages(rng: random.Random) -> list[bytes]:
    obs = {"v": 1, "kind": "obs", "tick": 0, "episode": 0, "step": 0,
           "observation": [2, 1, 0, 7, 1, 0], "reward": 0.0, "terminated": False,
           "truncated": False}  # fmt: skip
    return [
        rng.randbytes(rng.randrange(0, 200)),
        msgpack.packb({**obs, "v": 9}),
        msgpack.packb({**obs, "tick": 10**12, "reward": float("nan")}),
        msgpack.packb({**obs, "observation": [99] * 6}),
        msgpack.packb({"v": 1, "kind": "act", "tick": 0, "action": 77}),
        rng.randbytes(100_000),
        rng.randbytes(200_000),
    ]


def flood(endpoint: str, run: str, stop: threading.Event, counts: dict) -> None:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    root = f"wolfpack/{run}"
    keys = [f"{root}/agent/{i}/{k}" for i in (0, 1) for k in ("obs", "act", "snapshot")]
    keys += [f"{root}/world/state", f"{root}/world/episode", f"{root}/approximator/act"]
    rng = random.Random(0)
    with zenoh.open(conf) as z:
        while not stop.is_set():
            for key in keys:
                for payload in bad_messages(rng):
                    z.put(key, payload)
                    counts["sent"] = counts.get("sent", 0) + 1
            time.sleep(0.01)


def smaps_by_mapping(pid: int) -> dict[str, float]:
    """Resident MiB of a process by mapping (file name, [heap], [anon], ...)."""
    by: collections.Counter = collections.Counter()
    name = "[anon]"
    with open(f"/proc/{pid}/smaps") as f:
        for line in f:
            parts = line.split()
            if len(parts) >= 5 and "-" in parts[0] and ":" in parts[3]:
                name = parts[5].rsplit("/", 1)[-1] if len(parts) > 5 else "[anon]"
            elif parts[0] == "Rss:":
                by[name] += int(parts[1])
    return {k: round(v / 1024, 1) for k, v in by.most_common(8)}


def agent_smaps(up_pid: int) -> dict[str, float]:
    """The resident memory of agent 0 of the run under ``up_pid`` ({} if it is gone)."""
    try:
        for c in psutil.Process(up_pid).children():
            cmd = c.cmdline()
            if "agent" in cmd and "--id" in cmd and cmd[cmd.index("--id") + 1] == "0":
                return smaps_by_mapping(c.pid)
    except (OSError, psutil.Error):
        pass
    return {}


def run_one(name: str, work: Path) -> dict:
    base, episodes, world, flooded = RUNS[name]
    spec = write_spec(work, base, world)
    run = re.sub(r"[^A-Za-z0-9]+", "-", name).strip("-")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    argv = [
        *wolfpack_argv(), "up", "--spec", str(spec), "--episodes", str(episodes), "--run", run,
        "--runs-dir", str(work / "runs"), "--listen", endpoint, "--no-progress",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    log = (work / f"{run}.log").open("w")
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=work,
                            start_new_session=True)  # fmt: skip
    stop, counts, smaps = threading.Event(), {}, {}
    try:
        wait_for_port(port, timeout=30, exited=proc.poll)
        flooder = None
        if flooded:
            flooder = threading.Thread(target=flood, args=(endpoint, run, stop, counts))
            flooder.start()
        while proc.poll() is None:
            if flooded and counts.get("sent", 0) > 5000:
                smaps = agent_smaps(proc.pid) or smaps
            time.sleep(0.5)
        stop.set()
        if flooder is not None:
            flooder.join(30)
        if proc.returncode != 0:
            raise RuntimeError(f"{name}: up exited with {proc.returncode}, see {log.name}")
    finally:
        stop.set()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(60)
        log.close()
    run_dir = work / "runs" / run
    peaks = {p.name.removesuffix(".stats.json"): json.loads(p.read_text()).get("peak_rss_kib")
             for p in sorted(run_dir.glob("*.stats.json"))}  # fmt: skip
    return {"run": name, "peak_rss_kib": peaks, "flood_messages": counts.get("sent", 0),
            "agent_smaps_mib": smaps}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Peak RSS of every process of a run, clean and flooded."
    )
    p.add_argument("--only", nargs="+", choices=sorted(RUNS), help="a subset of the runs")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)
    machine = machine_info()
    print(f"machine: {machine_line(machine)}", flush=True)
    work = Path(tempfile.mkdtemp(prefix="agent-memory-"))
    results = []
    try:
        for name in args.only or RUNS:
            res = run_one(name, work)
            results.append(res)
            agents = [v for k, v in res["peak_rss_kib"].items() if k.startswith("agent")]
            print(f"  {name}: agents peak {max(agents) / 1024:.1f} MiB"
                  + (f" ({res['flood_messages']:,} bad messages)" if res["flood_messages"] else ""),
                  flush=True)  # fmt: skip
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print()
    print("| run | agent (max) | world | approximator | router | bad messages |")
    print("|---|---:|---:|---:|---:|---:|")
    worst = 0
    for res in results:
        pk = res["peak_rss_kib"]
        agent = max(v for k, v in pk.items() if k.startswith("agent"))
        worst = max(worst, agent)

        def mib(key: str, pk: dict = pk) -> str:
            return f"{pk[key] / 1024:.1f} MiB" if pk.get(key) else "-"

        row = [res["run"], f"{agent / 1024:.1f} MiB", mib("world-0"), mib("approximator-0"),
               mib("router-0"), f"{res['flood_messages']:,}"]  # fmt: skip
        print("| " + " | ".join(row) + " |")
    flooded = [r for r in results if r["agent_smaps_mib"]]
    for res in flooded:
        parts = ", ".join(f"{k} {v}" for k, v in res["agent_smaps_mib"].items())
        print(f"\nan agent's resident MiB by mapping while flooded: {parts}")
    met = worst * 1024 < TARGET_BYTES
    print(f"\ntarget every agent < 150 MB: worst {worst * 1024 / 1e6:.1f} MB -> "
          f"{'MET' if met else 'NOT MET'}")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out = {"machine": machine, "load_after": machine_info()["loadavg"], "runs": results}
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
