"""Benchmark: speed of the Khepera arena in one process, against a bare pymunk loop.

Run from the project root, in the project's virtualenv::

    python bench/arena_speed.py            # 3 rounds, about 3 minutes of CPU
    python bench/arena_speed.py --quick    # 1 short round

What is measured, for 2, 4 and 8 robots, in this one process: every workload runs in
alternating chunks of ``--chunk`` steps until each has used ``--seconds`` of CPU, and rates
are steps per CPU second of this process (on a shared machine the CPU share this process gets
swings from one second to the next; its own CPU time is far steadier than wall time), so the
ratios of one round are paired measurements on the same machine state:

* ``bare pymunk``: the same room built by :class:`world.arena.Arena` (walls, obstacles, the
  box, each robot's body, kinematic control body, pivot and gear joint), stepped as the arena
  steps it: per step, control velocities from a random action, ``substeps`` physics steps,
  and every robot's five ray casts (``segment_query_first``, the same filters and lengths);
  no rules, no bins, no resets, no collision handling beyond pymunk's own.
* ``bare, C calls``: the same, its ray casts and velocity settings made the way the arena
  makes them (chipmunk's ``cpSpaceSegmentQueryFirst`` with a reused result struct,
  ``cpBodySetVelocity``), so that ratio is the arena's own overhead alone.
* ``Arena.step``: the environment with uniformly random actions (its resets included:
  collisions end most random episodes within ~60 steps and every reset rebuilds the space).
* ``training``: the loop of ``wolfpack train --local`` (:func:`deploy.local.run_episodes`:
  lockstep, robots, WoLF-PHC learners with Table 4's parameters, no evaluation), for the
  joint 16-value state and the local option.

The table goes to stdout, the data to ``bench/out/arena_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import statistics
import time
from dataclasses import replace
from pathlib import Path

from _machine import machine_info, machine_line

from agents.policy import Learning, lane_states
from deploy.local import make_robots
from deploy.spec import load_spec
from world.arena import FAR_MM, ROBOT_RADIUS, SENSOR_ANGLES, Arena
from world.episodes import Lockstep

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "deploy" / "specs" / "arena-paper.toml"
OUT = ROOT / "bench" / "out" / "arena_speed.json"
AGENTS = (2, 4, 8)
DT = 0.04


def arena(n: int, observation: str = "joint") -> Arena:
    spec = load_spec(SPEC)
    world = replace(spec.world, agents=n, observation=observation)
    return world.build(spec.world_seed())


class Bare:
    """pymunk alone doing what one arena step does (see the module docstring); with
    ``c_queries`` the ray casts and velocity settings go through chipmunk's C functions, as
    the arena makes them, instead of pymunk's ``segment_query_first`` and setters."""

    def __init__(self, n: int, *, c_queries: bool = False) -> None:
        env = arena(n)
        env.reset(episode=0)
        self.env = env  # keeps the space alive
        self.n, self.cast = n, env._fast.ray if c_queries else None
        self.drive = env._fast.drive if c_queries else None
        self.rays = [math.radians(a) for a in SENSOR_ANGLES]
        self.speed = 50.0 / (env.substeps * DT)
        self.omega = math.radians(25.0) / (env.substeps * DT)
        self.rng = random.Random(0)

    def run(self, steps: int) -> None:
        env, cast, r = self.env, self.cast, ROBOT_RADIUS
        space, robots, controls, filters = env._space, env._robots, env._controls, env._filters
        speed, omega, rng, drive = self.speed, self.omega, self.rng, self.drive
        for _ in range(steps):
            for i in range(self.n):
                a = rng.randrange(4)
                th = robots[i].angle
                c = controls[i]
                if a == 0:
                    v, w = (speed * math.cos(th), speed * math.sin(th)), 0.0
                else:
                    v, w = (0.0, 0.0), (-omega, omega, 0.0)[a - 1]
                if drive is None:
                    c.velocity, c.angular_velocity = v, w
                else:
                    drive(c, v, w)
            for _ in range(env.substeps):
                space.step(DT)
            for i in range(self.n):
                px, py = robots[i].position
                th = robots[i].angle
                for a in self.rays:
                    cs, sn = math.cos(th + a), math.sin(th + a)
                    start = (px + r * cs, py + r * sn)
                    end = (px + (r + FAR_MM) * cs, py + (r + FAR_MM) * sn)
                    if cast is None:
                        space.segment_query_first(start, end, 0.0, filters[i])
                    else:
                        cast(start, end, filters[i])


class Env:
    """``Arena.step`` with uniformly random actions, resets included."""

    def __init__(self, n: int) -> None:
        self.env, self.n = arena(n), n
        self.rng = random.Random(0)
        self.episode = self.steps = 0
        self.env.reset(episode=0)

    def run(self, steps: int) -> None:
        env, rng, n = self.env, self.rng, self.n
        self.steps += steps
        for _ in range(steps):
            res = env.step([rng.randrange(4) for _ in range(n)])
            if res.terminated or res.truncated:
                self.episode += 1
                env.reset(episode=self.episode)


class Training:
    """``wolfpack train --local``'s loop (:func:`deploy.local.run_episodes`: lockstep, robots,
    WoLF-PHC learners with Table 4's parameters), run a number of ticks at a time."""

    def __init__(self, n: int, observation: str) -> None:
        spec = load_spec(SPEC)
        spec = replace(spec, world=replace(spec.world, agents=n, observation=observation))
        self.env = spec.world.build(spec.world_seed())
        self.robots = make_robots(spec, self.env.n_actions, self.env.observation_space)
        self.policies = [Learning(r) for r in self.robots]
        self.loop = Lockstep(self.env, 2**62)

    def run(self, steps: int) -> None:
        loop, robots, policies = self.loop, self.robots, self.policies
        for _ in range(steps):
            actions = []
            for r, p, v in zip(robots, policies, loop.views(), strict=True):
                acts, _, _ = p.decide(v, lane_states(r, v))
                p.after()
                actions.append(acts)
            loop.advance(actions)


def measure(workloads: dict, seconds: float, chunk: int) -> dict[str, float]:
    """Steps per CPU second of each workload, run in alternating chunks of ``chunk`` steps
    for about ``seconds`` of CPU each (CPU time of this process, so other processes on the
    machine change the rates less than they change wall time)."""
    cpu = dict.fromkeys(workloads, 0.0)
    steps = dict.fromkeys(workloads, 0)
    while min(cpu.values()) < seconds:
        for name, w in workloads.items():
            t = time.process_time()
            w.run(chunk)
            cpu[name] += time.process_time() - t
            steps[name] += chunk
    return {name: steps[name] / cpu[name] for name in workloads}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=3.0, help="CPU seconds per workload")
    p.add_argument("--chunk", type=int, default=200, help="steps per alternating chunk")
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    if args.quick:
        args.rounds, args.seconds = 1, 0.5
    machine = machine_info()
    rows: dict[str, list] = {}
    t_start = time.perf_counter()
    for rnd in range(args.rounds):
        for n in AGENTS:
            work = {
                "bare": Bare(n),
                "bare-c": Bare(n, c_queries=True),
                "env": Env(n),
                "train-joint": Training(n, "joint"),
                "train-local": Training(n, "local"),
            }
            rates = measure(work, args.seconds, args.chunk)
            for k, v in rates.items():
                rows.setdefault(f"{k}/{n}", []).append(v)
            rows.setdefault(f"ratio/{n}", []).append(rates["env"] / rates["bare"])
            rows.setdefault(f"ratio-c/{n}", []).append(rates["env"] / rates["bare-c"])
            for obs in ("joint", "local"):
                rows.setdefault(f"train-{obs}-ratio/{n}", []).append(
                    rates[f"train-{obs}"] / rates["bare"]
                )
            e = work["env"]
            rows.setdefault(f"episode/{n}", []).append(e.steps / max(1, e.episode))
        print(f"round {rnd + 1}/{args.rounds} done ({time.perf_counter() - t_start:.0f} s)")
    med = {k: statistics.median(v) for k, v in rows.items()}
    print(f"\nmachine: {machine_line(machine)}")
    print(f"{args.rounds} rounds; medians; ratios are per round, to the same round's bare loop\n")
    print(
        "| robots | rays | bare pymunk steps/s | bare, C calls | `Arena.step` steps/s | "
        "env / bare (per round) | env / bare, C calls | steps per random episode | "
        "training, joint (vs bare) | training, local (vs bare) |"
    )
    print("|---:|---:|---:|---:|---:|---|---|---:|---:|---:|")
    for n in AGENTS:
        per_round = ", ".join(f"{x:.2f}" for x in rows[f"ratio/{n}"])
        per_round_c = ", ".join(f"{x:.2f}" for x in rows[f"ratio-c/{n}"])
        print(
            f"| {n} | {5 * n} | {med[f'bare/{n}']:,.0f} | {med[f'bare-c/{n}']:,.0f} | "
            f"{med[f'env/{n}']:,.0f} | **{med[f'ratio/{n}']:.2f}** ({per_round}) | "
            f"{med[f'ratio-c/{n}']:.2f} ({per_round_c}) | {med[f'episode/{n}']:.0f} | "
            f"{med[f'train-joint/{n}']:,.0f} ({med[f'train-joint-ratio/{n}']:.2f}) | "
            f"{med[f'train-local/{n}']:,.0f} ({med[f'train-local-ratio/{n}']:.2f}) |"
        )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"machine": machine, "args": vars(args), "rows": rows}, indent=1))
    print(f"\ndata: {OUT}  ({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
