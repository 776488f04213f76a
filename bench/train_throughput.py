"""Benchmark: throughput and memory of in-process training on the grid.

Run from the project root::

    PYTHONPATH=. python bench/train_throughput.py            # full run (a few minutes)
    PYTHONPATH=. python bench/train_throughput.py --quick    # smoke test (seconds)

What is measured, every configuration in a fresh subprocess (this script in ``--child``
mode) so that each peak RSS is its own:

* ``training``: :func:`deploy.local.run_episodes`, the loop of ``train_local`` (Lockstep +
  Robot, robots from :func:`deploy.local.make_robots`), without evaluation, run directory or
  report (whose greedy check runs the solver and would dominate time and memory), for 1-4
  learning agents and a fixed number of episodes; a check at start-up confirms it walks the
  same trajectory as ``train_local``.
* ``env.step``: the bare environment, uniformly random actions from a ``random.Random``.
* ``Lockstep``: the Lockstep driver with random actions and no robots, which splits the
  learning overhead into driver and robot/learner parts.
* ``dense lists`` / ``dense numpy``: the 2-agent training loop with the learners of
  ``bench/_dense_variant.py``, which preallocate a row for every state of the space.
* ``imports only``: a child that only imports the modules, the RSS baseline.

Peak RSS is the child's own high-water mark, read at its end: ``VmHWM`` from
``/proc/self/status`` (KiB).  ``getrusage(RUSAGE_SELF).ru_maxrss`` is recorded in the JSON
too, but it is not used: Linux carries the pre-exec high-water mark across exec, and
``subprocess`` execs from a vfork that shares this parent's memory, so every child's
``ru_maxrss`` is at least the parent's peak (~42 MiB here, more than several children
use).  Off Linux ``ru_maxrss`` is the fallback.  Repeats run round-robin
over the configurations with the same seed, so every repeat does identical work and the
ratios of one round are paired measurements on the same machine state.  The table goes to
stdout, the data to ``bench/out/train_throughput.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import statistics
import subprocess
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

from _machine import machine_info, machine_line

from agents.robot import Robot
from deploy.local import make_robots, run_episodes, train_local
from deploy.spec import RunSpec, load_spec
from world.episodes import Lockstep
from world.grid import GridTransport

from _dense_variant import DenseListWoLFPHC, DenseNumpyWoLFPHC

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SPEC = ROOT / "deploy" / "specs" / "grid-paper.toml"
OUT_DIR = ROOT / "bench" / "out"
AGENTS = (1, 2, 3, 4)
DENSE_AGENTS = 2

# Episodes per agent count (n = 1, 2, 3, 4), a few seconds each on a ~3 GHz core.  Small
# teams converge within ~100 episodes to ~15-step episodes; 3 and 4 agents keep hitting the
# 500-step limit, so their step counts (and visited states) are far larger per episode.
DEFAULT_EPISODES = (30000, 10000, 200, 150)
QUICK_EPISODES = (400, 200, 4, 3)
DEFAULT_BASELINE_STEPS = 300_000
QUICK_BASELINE_STEPS = 20_000

LABELS = {
    "import": "imports only",
    "env": "env.step, random actions",
    "lockstep": "Lockstep, random actions",
    "train": "training (sparse, as shipped)",
    "dense-list": "training, dense lists",
    "dense-numpy": "training, dense numpy",
}


# -- the measured workloads (run inside a child) ---------------------------------------------
def bench_spec(spec: RunSpec, agents: int, episodes: int) -> RunSpec:
    """``spec`` with ``agents`` learners, ``episodes`` episodes and evaluation off."""
    spec = replace(
        spec,
        world=replace(spec.world, agents=agents),
        evaluation=replace(spec.evaluation, every=0),
    )
    return spec.with_overrides(episodes=episodes)


def sparse_robots(spec: RunSpec, env: GridTransport) -> list[Robot]:
    return make_robots(spec, env.n_actions, env.observation_space)


def dense_robots(cls: type) -> Callable[[RunSpec, GridTransport], list[Robot]]:
    def build(spec: RunSpec, env: GridTransport) -> list[Robot]:
        space = env.observation_space
        return [
            Robot(
                i,
                cls.from_config(
                    env.n_actions, spec.learner, seed=spec.agent_seed(i), n_states=space.size
                ),
                space,
            )
            for i in range(spec.world.agents)
        ]

    return build


ROBOTS = {
    "train": sparse_robots,
    "dense-list": dense_robots(DenseListWoLFPHC),
    "dense-numpy": dense_robots(DenseNumpyWoLFPHC),
}


def run_training(spec: RunSpec, build: Callable[[RunSpec, GridTransport], list[Robot]]) -> dict:
    """``train_local``'s loop with evaluation off and no run directory."""
    env = spec.world.build(spec.world_seed())
    t = time.perf_counter()
    robots = build(spec, env)
    setup = time.perf_counter() - t
    records: list[dict] = []
    t0, c0 = time.perf_counter(), time.process_time()
    # train_local's own loop; like train_local, keep the episode records for the report
    run_episodes(env, robots, spec.run.episodes, lambda s: records.append(s.to_dict()))
    steps = sum(r["steps"] for r in records)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rss_now = proc_status_kib("VmRSS")  # learners and records still alive
    return {
        "rss_now_kib": rss_now,
        "steps": steps,
        "episodes": len(records),
        "deliveries": sum(1 for r in records if r["delivered"]),
        "seconds": wall,
        "cpu_seconds": cpu,
        "steps_per_second": steps / wall,
        "setup_seconds": setup,
        "states_per_agent": [r.learner.n_states for r in robots],
        "allocated_rows": [getattr(r.learner, "size", r.learner.n_states) for r in robots],
        "trajectory_crc": zlib.crc32(json.dumps(records).encode()),
    }


def run_env(spec: RunSpec, budget: int) -> dict:
    """Bare ``env.reset`` / ``env.step`` with uniformly random joint actions."""
    env = spec.world.build(spec.world_seed())
    rng = random.Random(spec.run.seed)
    agents, n_actions = range(env.n_agents), env.n_actions
    steps = episodes = deliveries = 0
    t0, c0 = time.perf_counter(), time.process_time()
    while steps < budget:
        env.reset()
        episodes += 1
        while True:
            res = env.step([rng.randrange(n_actions) for _ in agents])
            steps += 1
            if res.terminated or res.truncated:
                deliveries += res.terminated
                break
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return _baseline_result(steps, episodes, deliveries, wall, cpu)


def run_lockstep(spec: RunSpec, budget: int) -> dict:
    """The Lockstep driver (views, advance, summaries) with random actions, no robots."""
    env = spec.world.build(spec.world_seed())
    rng = random.Random(spec.run.seed)
    agents, n_actions = range(env.n_agents), env.n_actions
    idle = [(None,)] * env.n_agents
    loop = Lockstep(env, 2**62)
    steps = episodes = deliveries = 0
    t0, c0 = time.perf_counter(), time.process_time()
    while steps < budget:
        loop.views()
        actions = idle if loop.expected_nil()[0] else [(rng.randrange(n_actions),) for _ in agents]
        for summary in loop.advance(actions):
            steps += summary.steps
            episodes += 1
            deliveries += summary.delivered
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return _baseline_result(steps, episodes, deliveries, wall, cpu)


def _baseline_result(steps: int, episodes: int, deliveries: int, wall: float, cpu: float) -> dict:
    return {
        "steps": steps,
        "episodes": episodes,
        "deliveries": deliveries,
        "seconds": wall,
        "cpu_seconds": cpu,
        "steps_per_second": steps / wall,
    }


def child(job: dict) -> dict:
    kind = job["kind"]
    spec = bench_spec(load_spec(job["spec"]), job.get("agents", 2), job.get("episodes", 1))
    if kind == "import":
        result: dict = {}
    elif kind == "env":
        result = run_env(spec, job["steps"])
    elif kind == "lockstep":
        result = run_lockstep(spec, job["steps"])
    else:
        result = run_training(spec, ROBOTS[kind])
    result["ru_maxrss_kib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    hwm = proc_status_kib("VmHWM")
    result["peak_rss_kib"] = hwm if hwm is not None else result["ru_maxrss_kib"]
    result.setdefault("rss_now_kib", proc_status_kib("VmRSS"))
    return result


def proc_status_kib(field: str) -> int | None:
    """A ``/proc/self/status`` memory field (``VmHWM``, ``VmRSS``) in KiB; None off Linux."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


# -- the parent: schedule children, summarise, print -----------------------------------------
def run_child(job: dict) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(job)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"child {job} failed ({proc.returncode}):\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def make_jobs(spec_path: str, episodes: Sequence[int], baseline_steps: int) -> list[dict]:
    jobs = [{"kind": "import", "agents": 2, "spec": spec_path}]
    for n, eps in zip(AGENTS, episodes, strict=True):
        jobs.append({"kind": "env", "agents": n, "steps": baseline_steps, "spec": spec_path})
        jobs.append({"kind": "lockstep", "agents": n, "steps": baseline_steps, "spec": spec_path})
        jobs.append({"kind": "train", "agents": n, "episodes": eps, "spec": spec_path})
        if n == DENSE_AGENTS:
            for kind in ("dense-list", "dense-numpy"):
                jobs.append({"kind": kind, "agents": n, "episodes": eps, "spec": spec_path})
    return jobs


def job_key(job: dict) -> str:
    return job["kind"] if job["kind"] == "import" else f"{job['kind']}/{job['agents']}"


def check_loop(spec: RunSpec) -> dict:
    """Does the re-typed loop walk the same trajectory as ``train_local``?"""
    spec = bench_spec(spec, DENSE_AGENTS, spec.run.episodes)
    ref = train_local(spec).report
    mine = run_training(spec, sparse_robots)
    theirs = {
        "steps": ref["training"]["steps"],
        "deliveries": ref["training"]["deliveries"],
        "states_per_agent": [lr["states"] for lr in ref["learners"]],
    }
    ours = {k: mine[k] for k in theirs}
    return {
        "agents": DENSE_AGENTS,
        "episodes": spec.run.episodes,
        "train_local": theirs,
        "bench_loop": ours,
        "identical": theirs == ours,
    }


def ratios(runs: list[dict], ref: list[dict]) -> list[float]:
    """Per-round ratios of steps/s (round r of ``runs`` over round r of ``ref``)."""
    return [a["steps_per_second"] / b["steps_per_second"] for a, b in zip(runs, ref, strict=True)]


def summarise(results: dict[str, list[dict]]) -> dict[str, dict]:
    base_rss = statistics.median(r["peak_rss_kib"] for r in results["import"])
    ref = results[f"train/{DENSE_AGENTS}"]
    out: dict[str, dict] = {}
    for key, runs in results.items():
        rss = statistics.median(r["peak_rss_kib"] for r in runs)
        s: dict = {
            "peak_rss_kib": rss,
            "peak_rss_over_imports_kib": rss - base_rss,
            "peak_rss_kib_runs": [r["peak_rss_kib"] for r in runs],
            "rss_now_kib_runs": [r["rss_now_kib"] for r in runs],
            "ru_maxrss_kib_runs": [r["ru_maxrss_kib"] for r in runs],
        }
        if key != "import":
            sps = [r["steps_per_second"] for r in runs]
            first = runs[0]
            n = key.split("/")[1]
            vs_2 = ratios(runs, ref)
            vs_env = ratios(runs, results[f"env/{n}"])
            s.update(
                agents=int(n),
                steps=first["steps"],
                episodes=first["episodes"],
                deliveries=first["deliveries"],
                deterministic=all(r["steps"] == first["steps"] for r in runs),
                steps_per_second_runs=sps,
                steps_per_second_median=statistics.median(sps),
                steps_per_second_min=min(sps),
                steps_per_second_max=max(sps),
                vs_2_agent_training_runs=vs_2,
                vs_2_agent_training_median=statistics.median(vs_2),
                vs_env_step_runs=vs_env,
                vs_env_step_median=statistics.median(vs_env),
                seconds_runs=[r["seconds"] for r in runs],
                cpu_seconds_runs=[r["cpu_seconds"] for r in runs],
            )
            if "states_per_agent" in first:
                s.update(
                    states_per_agent=first["states_per_agent"],
                    allocated_rows_per_agent=first["allocated_rows"],
                    setup_seconds_median=statistics.median(r["setup_seconds"] for r in runs),
                    trajectory_crc=first["trajectory_crc"],
                )
        out[key] = s
    return out


def _mib(kib: float) -> str:
    return f"{kib / 1024:.1f}"


def _ratio(median: float, runs: list[float]) -> str:
    if len(runs) < 2:
        return f"{median:.2f}"
    return f"{median:.2f} ({min(runs):.2f}–{max(runs):.2f})"


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    left = {0}  # first column text, the rest numbers

    def fmt(cells: list[str]) -> str:
        parts = [
            c.ljust(w) if i in left else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ]
        return "| " + " | ".join(parts) + " |"

    rule = ["-" * w if i in left else "-" * (w - 1) + ":" for i, w in enumerate(widths)]
    return "\n".join([fmt(headers), "| " + " | ".join(rule) + " |", *(fmt(r) for r in rows)])


def render(summary: dict[str, dict], keys: list[str]) -> str:
    headers = [
        "run",
        "agents",
        "episodes",
        "env steps",
        "steps/s median",
        "steps/s min–max",
        "vs 2-agent training",
        "vs env.step (same n)",
        "peak RSS MiB",
        "over imports MiB",
        "states/agent",
    ]
    rows = []
    for key in keys:
        s = summary[key]
        kind = key.split("/")[0]
        if kind == "import":
            rows.append([LABELS[kind], *["–"] * 7, _mib(s["peak_rss_kib"]), "0.0", "–"])
            continue
        states = s.get("states_per_agent")
        rows.append(
            [
                LABELS[kind],
                str(s["agents"]),
                f"{s['episodes']:,}",
                f"{s['steps']:,}",
                f"{s['steps_per_second_median']:,.0f}",
                f"{s['steps_per_second_min']:,.0f}–{s['steps_per_second_max']:,.0f}",
                _ratio(s["vs_2_agent_training_median"], s["vs_2_agent_training_runs"]),
                _ratio(s["vs_env_step_median"], s["vs_env_step_runs"]),
                _mib(s["peak_rss_kib"]),
                _mib(s["peak_rss_over_imports_kib"]),
                f"{states[0]:,}" if states else "–",
            ]
        )
    return markdown_table(headers, rows)


def dense_report(summary: dict[str, dict]) -> tuple[str, dict]:
    sparse = summary[f"train/{DENSE_AGENTS}"]
    lines = []
    data = {}
    rows = 0
    for kind in ("dense-list", "dense-numpy"):
        d = summary[f"{kind}/{DENSE_AGENTS}"]
        rows = d["allocated_rows_per_agent"][0]
        speed = [
            a / b
            for a, b in zip(
                d["steps_per_second_runs"], sparse["steps_per_second_runs"], strict=True
            )
        ]
        item = {
            "speed_vs_sparse_median": statistics.median(speed),
            "speed_vs_sparse_runs": speed,
            "extra_peak_rss_kib": d["peak_rss_kib"] - sparse["peak_rss_kib"],
            "setup_seconds": d["setup_seconds_median"],
            "same_trajectory": d["trajectory_crc"] == sparse["trajectory_crc"]
            and d["states_per_agent"] == sparse["states_per_agent"],
        }
        data[kind] = item
        lines.append(
            f"  {LABELS[kind]:<22} steps/s x{_ratio(item['speed_vs_sparse_median'], speed)} "
            f"of sparse; peak RSS {item['extra_peak_rss_kib'] / 1024:+.1f} MiB vs sparse; "
            f"setup {item['setup_seconds']:.2f} s; "
            f"same trajectory: {'yes' if item['same_trajectory'] else 'NO'}"
        )
    visited = sparse["states_per_agent"][0]
    head = (
        f"Dense vs sparse storage ({DENSE_AGENTS} agents, {sparse['episodes']:,} episodes): "
        f"|S| = observation_space.size = {rows:,} rows preallocated per agent, "
        f"{visited:,} visited ({visited / rows:.1%})"
    )
    return "\n".join([head, *lines]), data


# -- command line ----------------------------------------------------------------------------
def episodes_arg(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer list: {text!r}") from None
    if len(values) == 1:
        values = values * len(AGENTS)
    if len(values) != len(AGENTS) or min(values) < 1:
        raise argparse.ArgumentTypeError(
            f"give one count >= 1, or {len(AGENTS)} comma-separated counts (n = 1..4)"
        )
    return values


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description="In-process training throughput and peak memory on the grid, for 1-4 "
        "learning agents, against the bare environment and a dense-storage learner.",
    )
    p.add_argument(
        "--episodes",
        type=episodes_arg,
        help="training episodes per run: one count for every n, or four counts for n=1,2,3,4 "
        f"(default {','.join(map(str, DEFAULT_EPISODES))}; "
        f"--quick {','.join(map(str, QUICK_EPISODES))})",
    )
    p.add_argument("--repeats", type=int, help="runs of every configuration (default 3; --quick 1)")
    p.add_argument(
        "--baseline-steps",
        type=int,
        help=f"env steps of each random-action baseline run (default {DEFAULT_BASELINE_STEPS:,})",
    )
    p.add_argument("--spec", default=str(DEFAULT_SPEC), help="run spec (default: grid-paper)")
    p.add_argument(
        "--out",
        type=Path,
        help="JSON output (default bench/out/train_throughput.json, also with --quick; the "
        "JSON's settings.quick tells the two apart)",
    )
    p.add_argument("--quick", action="store_true", help="fast smoke run: tiny budgets, 1 repeat")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.episodes is None:
        args.episodes = QUICK_EPISODES if args.quick else DEFAULT_EPISODES
    if args.repeats is None:
        args.repeats = 1 if args.quick else 3
    if args.baseline_steps is None:
        args.baseline_steps = QUICK_BASELINE_STEPS if args.quick else DEFAULT_BASELINE_STEPS
    if args.out is None:
        args.out = OUT_DIR / "train_throughput.json"
    if args.repeats < 1 or args.baseline_steps < 1:
        p.error("--repeats and --baseline-steps must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.child is not None:
        print(json.dumps(child(json.loads(args.child))))
        return 0

    machine = machine_info()
    print(
        f"Machine: {machine_line(machine)}",
        flush=True,
    )
    spec = load_spec(args.spec)
    started = time.perf_counter()
    check = check_loop(spec)
    jobs = make_jobs(str(Path(args.spec).resolve()), args.episodes, args.baseline_steps)
    results: dict[str, list[dict]] = {job_key(j): [] for j in jobs}
    for rnd in range(args.repeats):
        for job in jobs:
            res = run_child(job)
            results[job_key(job)].append(res)
            sps = f"{res['steps_per_second']:,.0f} steps/s" if "steps_per_second" in res else ""
            print(
                f"  [round {rnd + 1}/{args.repeats}] {job_key(job):<14} {sps:>18}"
                f"  peak RSS {_mib(res['peak_rss_kib'])} MiB",
                file=sys.stderr,
                flush=True,
            )
    summary = summarise(results)
    elapsed = time.perf_counter() - started

    print()
    print(
        f"Spec {Path(args.spec).name} (digest {spec.digest()}), seed {spec.run.seed}, "
        f"evaluation off; {args.repeats} round(s), each configuration in a fresh process"
    )
    print()
    print(render(summary, list(results)))
    print()
    print(
        "vs 2-agent training / vs env.step: median over rounds of (this run's steps/s) / "
        "(same round's 2-agent sparse training, or bare env.step with the same n); "
        "brackets: range over rounds.\npeak RSS: the child's VmHWM; over imports: minus the "
        "imports-only child's. "
        "states/agent: visited states per agent at the end."
    )
    print()
    dense_text, dense_data = dense_report(summary)
    print(dense_text)
    print()
    print(
        f"Loop check vs train_local ({check['agents']} agents, {check['episodes']} episodes): "
        f"{'identical' if check['identical'] else 'DIFFERENT'} steps, deliveries and states "
        f"({check['train_local']['steps']:,} steps)"
    )
    if not all(s.get("deterministic", True) for s in summary.values()):
        print("WARNING: some configuration did different work across rounds", file=sys.stderr)
    print(f"Total {elapsed:.0f} s")

    payload = {
        "machine": machine,
        "settings": {
            "spec": str(Path(args.spec).resolve()),
            "spec_digest": spec.digest(),
            "seed": spec.run.seed,
            "episodes_per_agents": dict(zip(map(str, AGENTS), args.episodes, strict=True)),
            "baseline_steps": args.baseline_steps,
            "repeats": args.repeats,
            "quick": args.quick,
        },
        "loop_check": check,
        "results": summary,
        "dense_vs_sparse": dense_data,
        "raw": results,
        "elapsed_seconds": elapsed,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"Wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
