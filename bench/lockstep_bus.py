"""Benchmark: lockstep tick rate of the distributed runtime against a bare Zenoh probe.

Run from the project root, in the project's virtualenv::

    python bench/lockstep_bus.py             # 3 rounds, about 3 minutes
    python bench/lockstep_bus.py --quick     # 1 short round (about 30 s)

What is measured, in one invocation (machines here are noisy, so only ratios measured in
the same round are compared):

* ``probe n``: ``bench/_lockstep_probe.py``, bare zenoh-python with the topology of
  ``wolfpack up`` (a router process, the world and n agents as peers connected to it,
  multicast scouting off) and the callback style of ``world/server.py`` and
  ``agents/process.py``.  Per tick the world puts an obs-sized payload on each agent's key
  (BLOCK, express) and a state-sized one on the state key (DROP), then waits on a
  ``threading.Event`` until every agent answered with an act-sized payload, put from inside
  the agent's subscriber callback.  Payload sizes are those of our encoded ``Obs``, ``Act``
  and ``WorldState`` for n agents; no learning, no msgpack.  For n = 2, 4 and 8.
* ``real n``: ``wolfpack up`` with ``deploy/specs/grid-paper.toml`` (n = 2) and a temporary
  copy with ``[world] agents = 4`` (n = 4); the numbers come from the run directory's
  ``world-0.stats.json`` (ticks/s, tick latency, resends, drops) and every process's
  ``peak_rss_kib``.  Its ticks include the episode-end acknowledgement ticks; both sides
  count lockstep rounds per second.  Both measure tick latency from the first obs put to the
  last act received.

Probe and real runs are interleaved in every round (the order of each probe/real pair
alternates between rounds); the ratio real/probe is taken per round and its median
reported.  Targets (from the issue): real ticks/s >= 0.7 x the probe's with 2 agents, and
every agent process's peak RSS < 150 MB (10^6 bytes).  The table goes to stdout, the data
to ``bench/out/lockstep_bus.json``.
"""

from __future__ import annotations

import argparse
import contextlib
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
import time
import tomllib
from pathlib import Path

from _machine import machine_info, machine_line

from bus.net import free_port, wait_for_port
from bus.run import WorldState
from bus.ticks import Act, Obs

from _lockstep_probe import VARIANTS, variant_argv, variant_settings

ROOT = Path(__file__).resolve().parent.parent
PROBE = Path(__file__).resolve().with_name("_lockstep_probe.py")
DEFAULT_SPEC = ROOT / "deploy" / "specs" / "grid-paper.toml"
DEFAULT_OUT = ROOT / "bench" / "out" / "lockstep_bus.json"

AGENTS = (2, 4)
SAME_VARIANT = "same-as-up"  # the probe with the structure of `wolfpack up`
CLIENT_VARIANT = "client"  # ... and of `wolfpack up --mode client`
FAST_VARIANT = "direct-noexpress-nostate"  # the fastest found (bench/lockstep_variants.py)
# Episodes of the real runs: 2 agents learn to ~15-step episodes (~240 ticks/episode over
# the first 100); 4 agents keep hitting the 500-step limit.  About 10-15 s of ticks each.
DEFAULT_EPISODES = {2: 100, 4: 30}
QUICK_EPISODES = {2: 20, 4: 4}
RATIO_TARGETS = {2: 0.8, 4: 0.7}  # real ticks/s against the fastest probe's
P99_TARGET = 2.0  # real p99 against the fastest probe's, 2 agents
AGENT_RSS_TARGET_BYTES = 150 * 10**6


# -- machine -----------------------------------------------------------------------------------


def payload_sizes(n: int) -> dict:
    """Bytes of our encoded messages for n agents, with values typical mid-run."""
    obs_vec = (5, 3, 1) * n  # x, y, grasp of every agent, as the grid observes
    obs = Obs(20_000, (50,), (250,), (obs_vec,), (0.0,), (False,), (False,)).encode()
    act = Act(20_000, (3,), 50).encode()
    frame = {"cells": [[5, 3]] * n, "grasps": [1] * n, "target": [4, 4]}  # the grid's
    state = WorldState(20_000, 50, 250, "grid", obs_vec, (0.0,) * n, False, False, frame).encode()
    return {"obs": len(obs), "act": len(act), "state": len(state)}


# -- processes ---------------------------------------------------------------------------------
def stop_process(proc: subprocess.Popen, timeout: float = 5.0, *, group: bool = False) -> None:
    """SIGTERM ``proc``, SIGKILL it (and with ``group`` its process group) after timeout."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            proc.wait()
    if group:  # children of `wolfpack up` left behind if it was killed: our own group only
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)


class Spawner:
    """Child processes whose stdout/stderr go to files; always stopped by :meth:`stop_all`."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, argv: list[str], **kw) -> subprocess.Popen:
        out = (self.log_dir / f"{name}.out").open("w")
        err = (self.log_dir / f"{name}.err").open("w")
        with out, err:
            kw.setdefault("cwd", ROOT)
            proc = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL, **kw)
        self.procs.append((name, proc))
        return proc

    def record(self, name: str) -> dict:
        """The last JSON line a child printed."""
        lines = (self.log_dir / f"{name}.out").read_text().strip().splitlines()
        for line in reversed(lines):
            if line.startswith("{"):
                return json.loads(line)
        raise RuntimeError(f"{name} printed no result; stderr:\n{self.tail(name)}")

    def tail(self, name: str, n: int = 15) -> str:
        p = self.log_dir / f"{name}.err"
        lines = p.read_text(errors="replace").splitlines() if p.is_file() else []
        return "\n".join(f"  {line}" for line in lines[-n:])

    def stop_all(self, timeout: float = 5.0, *, group: bool = False) -> None:
        for _, proc in reversed(self.procs):
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
        for _, proc in self.procs:
            stop_process(proc, timeout, group=group)


def wait_or_fail(sp: Spawner, name: str, proc: subprocess.Popen, timeout: float) -> None:
    try:
        rc = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"{name} did not finish within {timeout:.0f}s") from None
    if rc != 0:
        raise RuntimeError(f"{name} exited with code {rc}; stderr:\n{sp.tail(name)}")


# -- one probe run -----------------------------------------------------------------------------
def run_probe(variant: str, n: int, seconds: float, warmup: int, work: Path) -> dict:
    """One run of the bare probe with the settings of ``variant`` (``_lockstep_probe.VARIANTS``)."""
    v = variant_settings(variant)
    sizes = payload_sizes(n)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log_dir = Path(tempfile.mkdtemp(prefix=f"probe-{variant}-{n}-", dir=work))
    sp = Spawner(log_dir)
    py = [sys.executable, str(PROBE)]
    common = ["--endpoint", endpoint, "--prefix", f"probe{port}", *variant_argv(v)]
    world_argv = [
        *py, "world", *common, "--agents", str(n), "--obs-bytes", str(sizes["obs"]),
        "--state-bytes", str(sizes["state"]), "--state", str(int(v["state"])),
        "--seconds", str(seconds), "--warmup", str(warmup),
    ]  # fmt: skip
    agent_argv = [*py, "agent", *common, "--act-bytes", str(sizes["act"]),
                  "--max-seconds", str(seconds + 120)]  # fmt: skip
    t0 = time.perf_counter()
    router_rec = None
    try:
        router = None
        if v["topology"] in ("router", "client"):
            router = sp.start("router", [*py, "router", "--listen", endpoint])
            wait_for_port(port, exited=router.poll)
            world = sp.start("world", world_argv)
        else:  # direct topologies: the world listens, the agents dial it
            world = sp.start("world", world_argv)
            wait_for_port(port, exited=world.poll)
        agents = [sp.start(f"agent-{i}", [*agent_argv, "--id", str(i)]) for i in range(n)]
        wait_or_fail(sp, "world", world, seconds + 120)
        for i, proc in enumerate(agents):
            wait_or_fail(sp, f"agent-{i}", proc, 15)
        if router is not None:
            stop_process(router)
            router_rec = sp.record("router")
        wall = time.perf_counter() - t0
        w = sp.record("world")
        agent_recs = [sp.record(f"agent-{i}") for i in range(n)]
    finally:
        sp.stop_all()
    lat = w["tick_latency_us"]
    return {
        "kind": "probe",
        "variant": variant,
        "settings": v,
        "agents": n,
        "payload_bytes": sizes,
        "ticks": w["ticks"],
        "seconds": w["seconds"],
        "wall_seconds": round(wall, 2),
        "ticks_per_second": w["ticks_per_second"],
        "p50_us": lat["p50"],
        "p99_us": lat["p99"],
        "max_us": lat["max"],
        "mean_us": lat["mean"],
        "stalls": len(w["stalls"]),
        "seconds_in_stalls": w["seconds_in_stalls"],
        "resends": w["resends"],
        "drops": w["stale_acts"],
        "rss_kib": {
            "world": w["peak_rss_kib"],
            "agents": [a["peak_rss_kib"] for a in agent_recs],
            "router": router_rec["peak_rss_kib"] if router_rec else None,
        },
        "world": w,
    }


# -- one real run ------------------------------------------------------------------------------
def spec_with_agents(spec: Path, n: int, work: Path) -> Path:
    """``spec`` itself for its own agent count, else a temporary copy with ``agents = n``."""
    text = spec.read_text()
    if tomllib.loads(text)["world"]["agents"] == n:
        return spec
    new, count = re.subn(r"(?m)^(\s*agents\s*=\s*)\d+", rf"\g<1>{n}", text, count=1)
    if count != 1 or tomllib.loads(new)["world"]["agents"] != n:
        raise RuntimeError(f"could not set [world] agents = {n} in a copy of {spec}")
    out = work / f"{spec.stem}-{n}agents.toml"
    out.write_text(new)
    return out


def wolfpack_argv(baseline: Path | None = None) -> list[str]:
    """How to start ``wolfpack``: this checkout's, or a ``baseline`` checkout's (its own
    ``.venv``, its own code: run with that checkout as the working directory)."""
    if baseline is not None:
        return [str(baseline / ".venv" / "bin" / "python"), "-m", "deploy.cli"]
    exe = Path(sys.executable).with_name("wolfpack")
    if exe.is_file():
        return [str(exe)]
    found = shutil.which("wolfpack")
    return [found] if found else [sys.executable, "-m", "deploy.cli"]


def run_real(
    n: int,
    episodes: int,
    spec: Path,
    work: Path,
    tag: str,
    timeout: float,
    mode: str = "peer",
    baseline: Path | None = None,
) -> dict:
    spec_path = spec_with_agents(spec, n, work)
    runs_dir = work / "runs"
    run = f"bench-lockstep-{tag}-{os.getpid()}"
    log_dir = Path(tempfile.mkdtemp(prefix=f"real{n}-", dir=work))
    sp = Spawner(log_dir)
    port = free_port()
    argv = [
        *wolfpack_argv(baseline), "up", "--spec", str(spec_path), "--episodes", str(episodes),
        "--seed", "0", "--run", run, "--runs-dir", str(runs_dir),
        "--listen", f"tcp/127.0.0.1:{port}", "--no-progress", "--mode", mode,
    ]  # fmt: skip
    t0 = time.perf_counter()
    try:
        extra = {} if baseline is None else {
            "cwd": baseline, "env": {**os.environ, "PYTHONPATH": str(baseline)}}  # fmt: skip
        proc = sp.start("up", argv, start_new_session=True, **extra)
        try:
            rc = proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"wolfpack up with {n} agents took over {timeout:.0f}s") from None
        wall = time.perf_counter() - t0
        if rc != 0:
            out = (log_dir / "up.out").read_text(errors="replace").splitlines()[-20:]
            raise RuntimeError(
                f"wolfpack up with {n} agents exited with code {rc}:\n"
                + "\n".join(out)
                + "\n"
                + sp.tail("up")
            )
    finally:
        sp.stop_all(15.0, group=True)
    run_dir = runs_dir / run

    def stats(name: str) -> dict:
        return json.loads((run_dir / f"{name}.stats.json").read_text())

    w = stats("world-0")
    lat = w["tick_latency_us"]
    return {
        "kind": "real",
        "mode": mode if baseline is None else f"baseline {baseline.name}",
        "agents": n,
        "episodes": w["episodes"],
        "ticks": w["ticks"],
        "seconds": w["seconds"],
        "wall_seconds": round(wall, 2),
        "ticks_per_second": w["ticks_per_second"],
        "p50_us": lat["p50"],
        "p99_us": lat["p99"],
        "max_us": lat["max"],
        "mean_us": round(w["seconds"] / w["ticks"] * 1e6, 1) if w["ticks"] else None,
        "stalls": w.get("stalls", {}).get("count"),
        "seconds_in_stalls": w.get("stalls", {}).get("seconds"),
        "resends": w["resends"],
        "drops": sum(w["drops"].values()),
        "drops_by_reason": w["drops"],
        "rss_kib": {
            "world": w.get("peak_rss_kib"),
            "agents": [stats(f"agent-{i}").get("peak_rss_kib") for i in range(n)],
            "router": stats("router-0").get("peak_rss_kib"),
        },
        "spec": str(spec_path),
    }


# -- report ------------------------------------------------------------------------------------
def median(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def mib(kib: int | None) -> str:
    return "-" if kib is None else f"{kib / 1024:.1f}"


def round_ratios(results: dict) -> dict:
    """The per-round ratios the targets are judged on (None where a run is missing)."""

    def ratio(a: str, b: str, field: str = "ticks_per_second") -> float | None:
        if a in results and b in results and results[b][field]:
            return round(results[a][field] / results[b][field], 3)
        return None

    out = {}
    for n in AGENTS:
        out[f"real/fast-{n}"] = ratio(f"real-{n}", f"probe-fast-{n}")
        out[f"real/same-{n}"] = ratio(f"real-{n}", f"probe-same-{n}")
        out[f"p99 real/fast-{n}"] = ratio(f"real-{n}", f"probe-fast-{n}", "p99_us")
        out[f"client/probe-client-{n}"] = ratio(f"real-client-{n}", f"probe-client-{n}")
        out[f"client/fast-{n}"] = ratio(f"real-client-{n}", f"probe-fast-{n}")
        out[f"real/base-{n}"] = ratio(f"real-{n}", f"base-{n}")
        out[f"base/fast-{n}"] = ratio(f"base-{n}", f"probe-fast-{n}")
    return {k: v for k, v in out.items() if v is not None}


def summarise(rounds: list[dict]) -> dict:
    """Medians per configuration over rounds, and the median of per-round ratios."""
    configs: dict[str, list[dict]] = {}
    for rnd in rounds:
        for key, res in rnd["results"].items():
            configs.setdefault(key, []).append(res)
    summary = {}
    for key, runs in configs.items():
        agent_rss = [a for r in runs for a in r["rss_kib"]["agents"] if a is not None]
        summary[key] = {
            "kind": runs[0]["kind"],
            "label": runs[0].get("variant") or runs[0].get("mode"),
            "agents": runs[0]["agents"],
            "runs": len(runs),
            "ticks_per_second": median(r["ticks_per_second"] for r in runs),
            "p50_us": median(r["p50_us"] for r in runs),
            "p99_us": median(r["p99_us"] for r in runs),
            "max_us": median(r["max_us"] for r in runs),
            "period_us": median(1e6 / r["ticks_per_second"] for r in runs),
            "stalls_per_10k": median(
                r["stalls"] / r["ticks"] * 1e4 for r in runs if r.get("stalls") is not None
            ),
            "stall_share": median(
                r["seconds_in_stalls"] / r["seconds"] for r in runs if r.get("stalls") is not None
            ),
            "resends": sum(r["resends"] for r in runs),
            "drops": sum(r["drops"] for r in runs),
            "peak_rss_kib": {
                "world": max((r["rss_kib"]["world"] or 0) for r in runs) or None,
                "agent": max(agent_rss) if agent_rss else None,
                "router": max((r["rss_kib"]["router"] or 0) for r in runs) or None,
            },
        }
    ratios = {}
    for key in sorted({k for rnd in rounds for k in rnd["ratios"]}):
        per_round = [rnd["ratios"][key] for rnd in rounds if key in rnd["ratios"]]
        ratios[key] = {"median": round(median(per_round), 3), "rounds": per_round}
    return {"configs": summary, "ratios": ratios}


ROW_ORDER = ("probe-fast", "probe-same", "real", "base", "probe-client", "real-client")
ROW_NAMES = {
    "probe-fast": "fastest bare probe",
    "probe-same": "bare probe, topology of `up`",
    "real": "**`wolfpack up`**",
    "base": "`wolfpack up` of the baseline checkout",
    "probe-client": "bare probe, clients of the router",
    "real-client": "`wolfpack up --mode client`",
}


def format_table(summary: dict) -> str:
    head = (
        "| run | agents | ticks/s | mean tick us | p50 us | p99 us | max us | ticks > 5 ms "
        "(per 10k; share of the time) | vs fastest probe | vs probe of its topology "
        "| vs baseline checkout | resends | drops | peak RSS world / agent / router MiB |"
    )
    lines = [head, "|---|---:|---:|---:|---:|---:|---:|---|---|---|---|---:|---:|---|"]
    configs, ratios = summary["configs"], summary["ratios"]

    def rr(key: str) -> str:
        r = ratios.get(key)
        if r is None:
            return "-"
        return f"{r['median']:.2f} ({', '.join(f'{x:.2f}' for x in r['rounds'])})"

    for n in AGENTS:
        for row in ROW_ORDER:
            c = configs.get(f"{row}-{n}")
            if c is None:
                continue
            vs_fast = vs_own = vs_base = "-"
            if row == "real":
                vs_fast, vs_own = rr(f"real/fast-{n}"), rr(f"real/same-{n}")
                vs_base = rr(f"real/base-{n}")
            elif row == "base":
                vs_fast = rr(f"base/fast-{n}")
            elif row == "real-client":
                vs_fast, vs_own = rr(f"client/fast-{n}"), rr(f"client/probe-client-{n}")
            name = ROW_NAMES[row] + (f" (`{c['label']}`)" if c["kind"] == "probe" else "")
            rss = c["peak_rss_kib"]
            stalls = "-"
            if c["stalls_per_10k"] is not None:
                stalls = f"{c['stalls_per_10k']:.1f} ({c['stall_share']:.1%})"
            lines.append(
                f"| {name} | {n} | {c['ticks_per_second']:,.0f} | {c['period_us']:,.0f} "
                f"| {c['p50_us']:,.0f} | {c['p99_us']:,.0f} | {c['max_us']:,.0f} | {stalls} "
                f"| {vs_fast} | {vs_own} | {vs_base} "
                f"| {c['resends']} | {c['drops']} "
                f"| {mib(rss['world'])} / {mib(rss['agent'])} / {mib(rss['router'])} |"
            )
    return "\n".join(lines)


def check_targets(summary: dict) -> dict:
    ratios = summary["ratios"]

    def med(key: str) -> float | None:
        r = ratios.get(key)
        return r["median"] if r else None

    targets = {}
    for n, want in RATIO_TARGETS.items():
        v = med(f"real/fast-{n}")
        targets[f"ticks_{n}_agents"] = {
            "target": f"real >= {want} x fastest probe's ticks/s",
            "value": v,
            "met": v is not None and v >= want,
        }
    v = med("p99 real/fast-2")
    targets["p99_2_agents"] = {
        "target": f"real p99 <= {P99_TARGET} x fastest probe's p99",
        "value": v,
        "met": v is not None and v <= P99_TARGET,
    }
    agent_rss = [
        c["peak_rss_kib"]["agent"]
        for c in summary["configs"].values()
        if c["kind"] == "real" and c["peak_rss_kib"]["agent"] is not None
    ]
    worst = max(agent_rss) if agent_rss else None
    targets["agent_peak_rss"] = {
        "target": f"every agent < {AGENT_RSS_TARGET_BYTES / 1e6:.0f} MB peak RSS",
        "value": round(worst * 1024 / 1e6, 1) if worst else None,
        "met": bool(worst and worst * 1024 < AGENT_RSS_TARGET_BYTES),
    }
    return targets


# -- main --------------------------------------------------------------------------------------
def round_plan(
    rnd: int, rng: random.Random, client: bool, baseline: bool = False
) -> list[tuple[str, int]]:
    """The runs of one round, in a shuffled order (a paired sample of the machine's state).
    With a baseline, ``real`` runs before ``base`` in even rounds and after it in odd ones
    (the two swap places if the shuffle put them the other way): a shuffle alone can leave
    the pair in one order in every round, and the order biases the pair (in one run of 5
    rounds here, at load 13-24, the first of the two was the faster in 8 of 10 pairs)."""
    plan = []
    for n in AGENTS:
        rows = ["probe-fast", "probe-same", "real"] + (["base"] if baseline else [])
        if client and n == 2:
            rows += ["probe-client", "real-client"]
        rng.shuffle(rows)
        if baseline:
            i, j = rows.index("real"), rows.index("base")
            if (i < j) != (rnd % 2 == 0):
                rows[i], rows[j] = rows[j], rows[i]
        plan += [(row, n) for row in rows]
    return plan


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Lockstep ticks/s of `wolfpack up` against bare zenoh-python probes "
        "(the fastest one found, and one of the same topology), measured interleaved.",
        epilog="Run from the project root inside its virtualenv. Writes the JSON to --out.",
    )
    p.add_argument("--repeats", type=int, default=None, help="rounds (default 5; 1 with --quick)")
    p.add_argument("--quick", action="store_true", help="1 round of short runs (smoke test)")
    p.add_argument(
        "--probe-seconds", type=float, default=None, help="timed phase of each probe (default 5)"
    )
    p.add_argument("--probe-warmup", type=int, default=300, help="untimed probe ticks first")
    p.add_argument(
        "--fast-variant",
        default=FAST_VARIANT,
        choices=sorted(VARIANTS),
        help=f"the fastest bare probe (default {FAST_VARIANT}; bench/lockstep_variants.py)",
    )
    p.add_argument("--no-client", action="store_true", help="skip the client-mode rows")
    p.add_argument("--episodes-2", type=int, default=None, help="episodes of the 2-agent run")
    p.add_argument("--episodes-4", type=int, default=None, help="episodes of the 4-agent run")
    p.add_argument("--spec", type=Path, default=DEFAULT_SPEC, help="spec of the real runs")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds allowed per real run")
    p.add_argument("--seed", type=int, default=0, help="seed of the per-round shuffles")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output path")
    p.add_argument("--keep", action="store_true", help="keep the run directories and logs")
    p.add_argument(
        "--baseline",
        type=Path,
        metavar="CHECKOUT",
        help="also run `wolfpack up` of another checkout (with its own .venv, e.g. a `git "
        "worktree` of an older commit) in every round: the 'vs baseline checkout' column",
    )
    return p


def _terminated(signum, frame) -> None:
    raise SystemExit(128 + signum)  # unwind through the finally blocks that stop children


def run_one(row: str, n: int, args, probe_s: float, eps: dict, work: Path, tag: str) -> dict:
    if row == "probe-fast":
        return run_probe(args.fast_variant, n, probe_s, args.probe_warmup, work)
    if row == "probe-same":
        return run_probe(SAME_VARIANT, n, probe_s, args.probe_warmup, work)
    if row == "probe-client":
        return run_probe(CLIENT_VARIANT, n, probe_s, args.probe_warmup, work)
    if row == "base":
        base = args.baseline.resolve()
        spec = base / args.spec.resolve().relative_to(ROOT)  # the same spec, of that checkout
        return run_real(n, eps[n], spec, work, tag, args.timeout, "peer", base)
    mode = "client" if row == "real-client" else "peer"
    return run_real(n, eps[n], args.spec, work, tag, args.timeout, mode)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _terminated)
    repeats = args.repeats or (1 if args.quick else 5)
    probe_s = args.probe_seconds or (1.5 if args.quick else 5.0)
    eps = dict(QUICK_EPISODES if args.quick else DEFAULT_EPISODES)
    eps[2] = args.episodes_2 or eps[2]
    eps[4] = args.episodes_4 or eps[4]
    machine = machine_info()
    print(f"machine: {machine_line(machine)}", flush=True)
    print(
        f"rounds {repeats}; probes {probe_s:g} s after {args.probe_warmup} warm-up ticks "
        f"(fastest: {args.fast_variant}); real runs {eps[2]} episodes (2 agents), "
        f"{eps[4]} episodes (4 agents)",
        flush=True,
    )
    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="lockstep-bus-"))
    rounds: list[dict] = []
    loads = [machine["loadavg"]]
    t_start = time.perf_counter()
    try:
        for rnd in range(repeats):
            results: dict[str, dict] = {}
            for row, n in round_plan(rnd, rng, not args.no_client, args.baseline is not None):
                res = run_one(row, n, args, probe_s, eps, work, f"r{rnd}{row}{n}")
                results[f"{row}-{n}"] = res
                print(
                    f"  round {rnd + 1}/{repeats} {row:12s} n={n}: "
                    f"{res['ticks_per_second']:8,.0f} ticks/s, p50 {res['p50_us']:6,.0f} us, "
                    f"p99 {res['p99_us']:7,.0f} us, max {res['max_us']:8,.0f} us, "
                    f"{res['ticks']} ticks, {res['resends']} resends, {res['drops']} drops "
                    f"({res['wall_seconds']:.1f} s wall)",
                    flush=True,
                )
            rounds.append({"round": rnd, "results": results, "ratios": round_ratios(results)})
            loads.append(machine_info()["loadavg"])
    finally:
        if args.keep:
            print(f"kept run directories and logs in {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    elapsed = time.perf_counter() - t_start

    summary = summarise(rounds)
    targets = check_targets(summary)
    load1 = [x[0] for x in loads]
    print()
    print(f"Lockstep bus, medians of {repeats} round(s) ({elapsed:.0f} s); ratios: median of "
          f"per-round ratios (rounds in brackets); load average (1 min) during the run "
          f"{min(load1):.1f}-{max(load1):.1f} on {machine['cores']} cores")  # fmt: skip
    print()
    print(format_table(summary))
    print()
    for t in targets.values():
        print(f"target {t['target']}: {t['value']} -> {'MET' if t['met'] else 'NOT MET'}")

    out = {
        "machine": machine,
        "loadavg": loads,
        "settings": {
            "repeats": repeats,
            "quick": args.quick,
            "probe_seconds": probe_s,
            "probe_warmup": args.probe_warmup,
            "fast_variant": args.fast_variant,
            "episodes": eps,
            "spec": str(args.spec),
        },
        "payload_bytes": {n: payload_sizes(n) for n in AGENTS},
        "rounds": rounds,
        "summary": summary,
        "targets": targets,
        "elapsed_seconds": round(elapsed, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
