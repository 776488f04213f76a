"""The second phase on the arena: Q-tables learned from Table 2's starts only, then the greedy
team from the 100 held-out random starts with the Q-tables alone, with the kernel smoother
(eqs. 16-21) and with the MLP (eq. 22) answering the states a robot's table never visited,
and with the approximator also asked in visited rows that loop.

Run from the project root, in the project's virtualenv::

    python bench/arena_second_phase.py                       # seeds 10-14, 10,000 episodes
    python bench/arena_second_phase.py --seeds 10,11 --episodes 3000 --jobs 2

Per seed (one subprocess each): train ``arena-learn`` with ``[world] starts = "tests"`` (the
first phase from Table 2's three starts only: local observation, Table 4, shaping, ours), fit
kernel and MLP on the final snapshots (the approximator's default options, as ``wolfpack
eval`` fits them), then play ``tests`` and ``random`` of ``world/arenas/paper.eval.json``:

* ``qtable``: eq. 26, the tables alone (an unvisited state gets the table's default);
* ``kernel``, ``mlp``: the model answers where the robot's table never visited the state
  (``Robot.knows``, ``ask = "unvisited"``);
* ``kernel+loop``, ``mlp+loop``: also where the team's joint observation repeats within
  the episode (the robots are told their joint state came back: a greedy loop in visited
  rows), the model answers instead of the table.  Not the paper's policy.

Reported per seed: delivered per method, and kernel minus table, MLP minus table.
Writes ``bench/out/arena_second_phase.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

from _children import run_child, write_rows
from _machine import machine_info, machine_line

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "deploy" / "specs" / "arena-learn.toml"
OUT = ROOT / "bench" / "out" / "arena_second_phase.json"
METHODS = ("qtable", "kernel", "mlp", "kernel+loop", "mlp+loop")
SETS = ("tests", "random")
EPISODE_BASE = 1 << 32


def first_phase_spec(seed: int, episodes: int):
    from deploy.spec import load_spec

    spec = load_spec(SPEC)
    world = replace(spec.world, starts="tests", tests_share=None, start_clearance=None)
    return replace(spec, world=world, evaluation=replace(spec.evaluation, every=0)).with_overrides(
        seed=seed, episodes=episodes, name=f"second-phase-{seed}"
    )


def rollout(env, robots, start, k, answers=None, loop_ask=False) -> dict:
    """One greedy episode; ``answers[col](observation)`` is the model's action for robot
    ``col`` (None: the tables alone)."""
    joint = env.reset(start, episode=EPISODE_BASE + k)
    obs = env.observations()
    seen = Counter([joint])
    asked = 0
    while True:
        repeat = seen[joint] > 1
        acts = []
        for col, (r, o) in enumerate(zip(robots, obs, strict=True)):
            if answers is not None and (not r.knows(r.space.index(o)) or (loop_ask and repeat)):
                acts.append(answers[col](o))
                asked += 1
            else:
                acts.append(r.greedy_action(o))
        res = env.step(acts)
        obs, joint = res.observations, res.observation
        seen[joint] += 1
        if res.terminated or res.truncated:
            return {"delivered": env.outcome == "delivered", "steps": env.steps,
                    "outcome": env.outcome, "asked": asked}  # fmt: skip


def run_seed(seed: int, episodes: int, sets=SETS) -> dict:
    import numpy as np

    from approximator.data import from_snapshots
    from approximator.models import build_model
    from deploy.local import make_robots, run_episodes

    spec = first_phase_spec(seed, episodes)
    env = spec.world.build(spec.world_seed())
    robots = make_robots(spec, env.n_actions, env.observation_space)
    cpu0 = time.process_time()
    outcomes: list[str] = []
    run_episodes(env, robots, episodes, lambda s: outcomes.append(s.outcome),
                 shaping=spec.shaping())  # fmt: skip
    train_cpu = time.process_time() - cpu0
    snaps = {r.agent_id: r.snapshot() for r in robots}
    data = from_snapshots(snaps, env.observation_space)
    models, fit_cpu = {}, {}
    for method in ("kernel", "mlp"):
        t = time.process_time()
        model = build_model(method)
        model.fit(data, env.observation_space)
        models[method] = model
        fit_cpu[method] = round(time.process_time() - t, 1)

    def answers_of(model):
        out = []
        for col in range(len(robots)):
            cache: dict = {}

            def answer(o, col=col, cache=cache):
                key = tuple(o)
                if key not in cache:
                    acts, _ = model.act(np.array([key], dtype=np.int64))
                    cache[key] = int(acts[0, col])
                return cache[key]

            out.append(answer)
        return out

    play = spec.world.build(spec.world_seed())
    starts = play.evaluation_starts()
    results: dict = {}
    t = time.process_time()
    for name in sets:
        for method in METHODS:
            base = method.split("+")[0]
            answers = None if base == "qtable" else answers_of(models[base])
            rolls = [rollout(play, robots, s, k, answers, loop_ask=method.endswith("+loop"))
                     for k, s in enumerate(starts[name])]  # fmt: skip
            steps = [r["steps"] for r in rolls if r["delivered"]]
            results[f"{name}/{method}"] = {
                "starts": len(rolls),
                "delivered": sum(r["delivered"] for r in rolls),
                "collisions": sum(r["outcome"] == "collision" for r in rolls),
                "mean_steps": round(statistics.mean(steps), 1) if steps else None,
                "asked_share": round(sum(r["asked"] for r in rolls)
                                     / max(1, 2 * sum(r["steps"] for r in rolls)), 4),
            }  # fmt: skip
        print(f"[seed {seed}] {name}: " + ", ".join(
            f"{m} {results[f'{name}/{m}']['delivered']}" for m in METHODS),
            file=sys.stderr, flush=True)  # fmt: skip
    return {
        "seed": seed,
        "episodes": episodes,
        "train_cpu_seconds": round(train_cpu, 1),
        "fit_cpu_seconds": fit_cpu,
        "eval_cpu_seconds": round(time.process_time() - t, 1),
        "training_outcomes_last_1000": dict(Counter(outcomes[-1000:])),
        "states": [r.learner.n_states for r in robots],
        "samples": int(data.n_samples),
        "results": results,
    }


def child(job: dict) -> dict:
    return run_child(__file__, job)


def table(rows: list[dict], sets=SETS) -> str:
    lines = [
        "| seed | starts | " + " | ".join(METHODS) + " | kernel - table | MLP - table | "
        "asked (kernel, mlp, kernel+loop) |",
        "|---|---|" + "---:|" * (len(METHODS) + 2) + "---|",
    ]
    for name in sets:
        for r in sorted(rows, key=lambda r: r["seed"]):
            res = r["results"]
            d = {m: res[f"{name}/{m}"]["delivered"] for m in METHODS}
            n = res[f"{name}/qtable"]["starts"]
            asked = ", ".join(f"{100 * res[f'{name}/{m}']['asked_share']:.0f} %"
                              for m in ("kernel", "mlp", "kernel+loop"))  # fmt: skip
            lines.append(
                f"| {r['seed']} | {name} (/{n}) | "
                + " | ".join(str(d[m]) for m in METHODS)
                + f" | {d['kernel'] - d['qtable']:+d} | {d['mlp'] - d['qtable']:+d} | {asked} |"
            )
        med = {m: statistics.median(r["results"][f"{name}/{m}"]["delivered"] for r in rows)
               for m in METHODS}  # fmt: skip
        lines.append(
            f"| median | {name} | "
            + " | ".join(f"{med[m]:g}" for m in METHODS)
            + f" | {med['kernel'] - med['qtable']:+g} | {med['mlp'] - med['qtable']:+g} | |"
        )
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="10,11,12,13,14")
    ap.add_argument("--episodes", type=int, default=10_000)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--sets", default=",".join(SETS), help="held-out sets to play")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(run_seed(**json.loads(args.child))))
        return 0
    seeds = [int(s) for s in args.seeds.split(",")]
    before = machine_info()
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        sets = args.sets.split(",")
        jobs = [{"seed": s, "episodes": args.episodes, "sets": sets} for s in seeds]
        rows = list(pool.map(child, jobs))
    wall = time.perf_counter() - t0
    write_rows(args.out, __file__, wall, before, rows)
    print(f"{len(seeds)} seeds in {wall:.0f} s wall; {machine_line(before)}")
    print(table(rows, sets))
    return 0


if __name__ == "__main__":
    sys.exit(main())
