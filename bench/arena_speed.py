"""Benchmark: speed of the Khepera arena in one process, against a bare pymunk loop.

Run from the project root, in the project's virtualenv::

    python bench/arena_speed.py            # 3 rounds, about 2 minutes
    python bench/arena_speed.py --quick    # 1 short round

What is measured, for 2, 4 and 8 robots, interleaved round by round in this one process (so
that the ratios of one round are paired measurements on the same machine state):

* ``bare pymunk``: the same room built by :class:`world.arena.Arena` (walls, obstacles, the
  box, each robot's body, kinematic control body, pivot and gear joint), stepped as the arena
  steps it: per step, control velocities from a random action, ``substeps`` physics steps,
  and every robot's five ray casts (``segment_query_first``, the same filters and lengths);
  no rules, no bins, no resets, no collision handling beyond pymunk's own.
* ``Arena.step``: the environment with uniformly random actions (its resets included:
  collisions end most random episodes within ~60 steps and every reset rebuilds the space).
* ``training``: :func:`deploy.local.run_episodes`, the loop of ``wolfpack train --local``
  (lockstep, robots, WoLF-PHC learners with Table 4's parameters, evaluation off), for the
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

from deploy.local import make_robots, run_episodes
from deploy.spec import load_spec
from world.arena import FAR_MM, ROBOT_RADIUS, SENSOR_ANGLES, Arena

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "deploy" / "specs" / "arena-paper.toml"
OUT = ROOT / "bench" / "out" / "arena_speed.json"
AGENTS = (2, 4, 8)
DT = 0.04


def arena(n: int, observation: str = "joint") -> Arena:
    spec = load_spec(SPEC)
    world = replace(spec.world, agents=n, observation=observation)
    return world.build(spec.world_seed())


def bare_loop(n: int, seconds: float) -> float:
    """Steps/s of pymunk alone doing what one arena step does (see the module docstring)."""
    env = arena(n)
    env.reset(episode=0)
    space, robots, controls = env._space, env._robots, env._controls  # the same bodies
    filters = env._filters
    rays = [math.radians(a) for a in SENSOR_ANGLES]
    substeps, r = env.substeps, ROBOT_RADIUS
    speed, omega = 50.0 / (substeps * DT), math.radians(25.0) / (substeps * DT)
    rng = random.Random(0)
    steps = 0
    t0 = time.perf_counter()
    while True:
        for i in range(n):
            a = rng.randrange(4)
            th = robots[i].angle
            c = controls[i]
            if a == 0:
                c.velocity = (speed * math.cos(th), speed * math.sin(th))
                c.angular_velocity = 0.0
            else:
                c.velocity = (0.0, 0.0)
                c.angular_velocity = (-omega, omega, 0.0)[a - 1]
        for _ in range(substeps):
            space.step(DT)
        for i in range(n):
            px, py = robots[i].position
            th = robots[i].angle
            for a in rays:
                cs, sn = math.cos(th + a), math.sin(th + a)
                space.segment_query_first(
                    (px + r * cs, py + r * sn),
                    (px + (r + FAR_MM) * cs, py + (r + FAR_MM) * sn),
                    0.0,
                    filters[i],
                )
        steps += 1
        if steps % 64 == 0 and time.perf_counter() - t0 > seconds:
            return steps / (time.perf_counter() - t0)


def env_loop(n: int, seconds: float) -> tuple[float, float]:
    """Steps/s of Arena.step with random actions; and steps per episode."""
    env = arena(n)
    rng = random.Random(0)
    episode = 0
    env.reset(episode=episode)
    steps = 0
    t0 = time.perf_counter()
    while True:
        res = env.step([rng.randrange(4) for _ in range(n)])
        steps += 1
        if res.terminated or res.truncated:
            episode += 1
            env.reset(episode=episode)
        if steps % 64 == 0 and time.perf_counter() - t0 > seconds:
            return steps / (time.perf_counter() - t0), steps / max(1, episode)


def training(n: int, observation: str, episodes: int) -> tuple[float, int]:
    """Steps/s of train --local's loop; and the states agent 0 visited."""
    spec = load_spec(SPEC)
    spec = replace(
        spec,
        world=replace(spec.world, agents=n, observation=observation),
        evaluation=replace(spec.evaluation, every=0),
    ).with_overrides(episodes=episodes)
    env = spec.world.build(spec.world_seed())
    robots = make_robots(spec, env.n_actions, env.observation_space)
    steps = [0]
    t0 = time.perf_counter()
    run_episodes(env, robots, episodes, lambda s: steps.__setitem__(0, steps[0] + s.steps))
    return steps[0] / (time.perf_counter() - t0), robots[0].learner.n_states


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=2.0, help="per env/bare measurement")
    p.add_argument("--episodes", type=int, default=150, help="training episodes per run")
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    if args.quick:
        args.rounds, args.seconds, args.episodes = 1, 0.5, 20
    machine = machine_info()
    rows: dict[str, list] = {}
    t_start = time.perf_counter()
    for rnd in range(args.rounds):
        for n in AGENTS:
            bare = bare_loop(n, args.seconds)
            env, per_episode = env_loop(n, args.seconds)
            rows.setdefault(f"bare/{n}", []).append(bare)
            rows.setdefault(f"env/{n}", []).append(env)
            rows.setdefault(f"ratio/{n}", []).append(env / bare)
            rows.setdefault(f"episode/{n}", []).append(per_episode)
            for obs in ("joint", "local"):
                rate, states = training(n, obs, args.episodes)
                rows.setdefault(f"train-{obs}/{n}", []).append(rate)
                rows.setdefault(f"train-{obs}-ratio/{n}", []).append(rate / bare)
                rows.setdefault(f"states-{obs}/{n}", []).append(states)
        print(f"round {rnd + 1}/{args.rounds} done ({time.perf_counter() - t_start:.0f} s)")
    med = {k: statistics.median(v) for k, v in rows.items()}
    print(f"\nmachine: {machine_line(machine)}")
    print(f"{args.rounds} rounds; medians; ratios are per round, to the same round's bare loop\n")
    print(
        "| robots | rays | bare pymunk steps/s | `Arena.step` steps/s | env / bare (per round) "
        "| steps per random episode | training, joint (vs bare) | training, local (vs bare) |"
    )
    print("|---:|---:|---:|---:|---|---:|---:|---:|")
    for n in AGENTS:
        per_round = ", ".join(f"{x:.2f}" for x in rows[f"ratio/{n}"])
        print(
            f"| {n} | {5 * n} | {med[f'bare/{n}']:,.0f} | {med[f'env/{n}']:,.0f} | "
            f"**{med[f'ratio/{n}']:.2f}** ({per_round}) | {med[f'episode/{n}']:.0f} | "
            f"{med[f'train-joint/{n}']:,.0f} ({med[f'train-joint-ratio/{n}']:.2f}) | "
            f"{med[f'train-local/{n}']:,.0f} ({med[f'train-local-ratio/{n}']:.2f}) |"
        )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"machine": machine, "args": vars(args), "rows": rows}, indent=1))
    print(f"\ndata: {OUT}  ({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
