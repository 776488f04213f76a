"""Benchmark: synchronous training over ROS 2 against the built-in arena over Zenoh.

Run from the project root, in the project's virtualenv (the ros2 extra)::

    python bench/ros2_speed.py                # 2 rounds of arena-learn, 20 episodes each
    python bench/ros2_speed.py --compare 10000  # also count differing observations over DDS

Per round, interleaved (the order alternates), the same spec and seed (arena-learn shortened
to ``--episodes`` episodes of at most ``--max-steps`` steps):

* ``arena``: ``wolfpack up`` on the built-in arena (world, agents and bus as always);
* ``ros2``: ``wolfpack up`` with ``[world] kind = "ros2"`` against ``wolfpack ros2 sim
  --clock sync`` (the world's physics are the sim's, reached over Fast DDS).

Ticks per second come from each run's ``world-0.stats.json`` (training ticks over the world's
serving time); the ratio ros2/arena is taken per round, its median reported (target >= 0.5).
The latency from a robot's last reading (the sim's last message of a step) to its command
(the last robot's Twist of the next step: the world, the agents and both buses in between)
comes from the sim's ``--stats`` file, p50 and p99.  ``--compare N``: N random-action steps
of the ros2 world against the built-in arena in this process (the sim in another), counting
the observations that differ.  Each run uses its own ``ROS_DOMAIN_ID`` on localhost only.
The table goes to stdout, the data to ``bench/out/ros2_speed.json``.
"""

from __future__ import annotations

import argparse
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._machine import machine_info, machine_line  # noqa: E402
from bus.net import free_port  # noqa: E402

SPEC = ROOT / "deploy" / "specs" / "arena-learn.toml"


def spec_text(kind: str, episodes: int, max_steps: int) -> str:
    text = SPEC.read_text().replace('kind = "arena"', f'kind = "{kind}"')
    text = text.replace("episodes = 30000", f"episodes = {episodes}")
    text = text.replace("max_steps = 2000 ", f"max_steps = {max_steps} ")
    text = text.replace("[evaluation]\nevery = 1000", "[evaluation]\nevery = 0")
    if kind == "ros2":
        text = text.replace("sensor_noise = 0.0\n", "").replace("bearing_noise = 0.0\n", "")
    return text


def env_for(domain: int) -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT), ROS_DOMAIN_ID=str(domain),
                ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")  # fmt: skip


def wolfpack(*args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", "--log-level", "WARNING", *args]


def one_run(tmp: Path, kind: str, episodes: int, max_steps: int, domain: int) -> dict:
    name = f"{kind}-{domain}"
    spec = tmp / f"{name}.toml"
    spec.write_text(spec_text(kind, episodes, max_steps))
    env = env_for(domain)
    sim = None
    stats = tmp / f"sim-{domain}.json"
    if kind == "ros2":
        sim = subprocess.Popen(wolfpack("ros2", "sim", "--clock", "sync", "--stats", str(stats)),
                               env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        r = subprocess.run(
            wolfpack("up", "--spec", str(spec), "--run", name, "--runs-dir", str(tmp),
                     "--listen", f"tcp/127.0.0.1:{free_port()}", "--no-progress",
                     "--no-approximator"),
            env=env, capture_output=True, text=True, timeout=3600,
        )  # fmt: skip
        if r.returncode != 0:
            raise RuntimeError(f"{kind} run failed:\n{r.stdout[-4000:]}\n{r.stderr[-2000:]}")
    finally:
        if sim is not None:
            os.killpg(sim.pid, signal.SIGINT)
            sim.wait(60)
    world = json.loads((tmp / name / "world-0.stats.json").read_text())
    out = {"ticks": world["ticks"], "ticks_per_second": world["ticks_per_second"],
           "tick_latency_us": world["tick_latency_us"]}  # fmt: skip
    if kind == "ros2":
        out["sim"] = json.loads(stats.read_text())
    return out


def compare(steps: int, domain: int) -> dict:
    """``steps`` random-action steps of the ros2 world and the built-in arena side by side."""
    os.environ.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    from world.arena import Arena, load_arena
    from world.ros2.world import Ros2World

    sim = subprocess.Popen(wolfpack("ros2", "sim", "--clock", "sync"), env=env_for(domain),
                           start_new_session=True, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)  # fmt: skip
    lay = load_arena("paper")
    kw = dict(observation="local", starts="mix", tests_share=0.25, start_clearance=40.0, seed=0)
    arena, world = Arena(lay, 2, 2000, **kw), Ros2World(lay, 2, 2000, **kw)
    rng = random.Random(0)
    done = differ = episode = 0
    t0 = time.perf_counter()
    try:
        while done < steps:
            differ += arena.reset(episode=episode) != world.reset(episode=episode)
            episode += 1
            while not arena.done and done < steps:
                acts = [rng.randrange(4), rng.randrange(4)]
                a, b = arena.step(acts), world.step(acts)
                done += 1
                differ += (a.observations, a.rewards, a.terminated) != (
                    b.observations, b.rewards, b.terminated)  # fmt: skip
    finally:
        world.close()
        os.killpg(sim.pid, signal.SIGINT)
        sim.wait(60)
    return {"steps": done, "episodes": episode, "differ": differ,
            "steps_per_second": round(done / (time.perf_counter() - t0), 1)}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--compare", type=int, default=0, metavar="N")
    args = ap.parse_args()
    machine = machine_info()
    base = 1 + os.getpid() % 200
    rows, ratios = [], []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for k in range(args.rounds):
            order = ("arena", "ros2") if k % 2 == 0 else ("ros2", "arena")
            got = {kind: one_run(tmp, kind, args.episodes, args.max_steps, base + 2 * k + j)
                   for j, kind in enumerate(order)}  # fmt: skip
            ratio = got["ros2"]["ticks_per_second"] / got["arena"]["ticks_per_second"]
            ratios.append(ratio)
            rows.append({"round": k, **got, "ratio": round(ratio, 3),
                         "loadavg": os.getloadavg()})  # fmt: skip
            lat = got["ros2"]["sim"]["latency_us"]
            load = " ".join(f"{x:.1f}" for x in os.getloadavg())
            print(f"round {k}: arena {got['arena']['ticks_per_second']:.0f} ticks/s, ros2 "
                  f"{got['ros2']['ticks_per_second']:.0f} ticks/s, ratio {ratio:.2f}; reading "
                  f"to command p50 {lat['p50']} us, p99 {lat['p99']} us (load {load})",
                  flush=True)  # fmt: skip
        compared = compare(args.compare, base + 2 * args.rounds) if args.compare else None
    median = round(statistics.median(ratios), 3)
    result = {"machine": machine, "rounds": rows, "median_ratio": median, "compare": compared}
    out = ROOT / "bench" / "out"
    out.mkdir(exist_ok=True)
    (out / "ros2_speed.json").write_text(json.dumps(result, indent=1))
    print(machine_line(machine))
    print(
        f"median ros2/arena ticks/s over {args.rounds} rounds: {result['median_ratio']} "
        "(target >= 0.5)"
    )
    if compared:
        print(
            f"observations differing: {compared['differ']} of {compared['steps']} steps "
            f"({compared['steps_per_second']} steps/s side by side)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
