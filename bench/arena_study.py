"""Study: does the Khepera arena (section 4.2) learn, seed by seed, on held-out starts?

Run from the project root, in the project's virtualenv::

    python bench/arena_study.py                        # learn, control and paper, seeds 10-14
    python bench/arena_study.py --configs learn:30000 --seeds 10,11,12,13,14 --jobs 2
    python bench/arena_study.py --quick                # 2 seeds, a few hundred episodes
    python bench/arena_study.py --table                # the tables again, from the JSON

Configurations (``name:episodes`` on the command line; defaults below):

* ``learn`` (30,000 episodes): ``deploy/specs/arena-learn.toml`` as it is: local observation,
  Table 4, potential-based shaping, training starts mixed (a quarter from Table 2's tests,
  the rest random 40 mm from walls).  Shaping, the local state and the mixed starts are
  ours, not the paper's.
* ``control`` (5,000 episodes, a smaller budget): the same spec with ``[reward] shaping =
  "none"``: what shaping adds.  Its episodes run long (most reach the 2,000-step limit), so
  the budget is smaller; the table says so.
* ``paper`` (5,000 episodes): ``deploy/specs/arena-paper.toml`` as it is (joint state,
  Table 4, random starts 210 mm from everything, the paper's rewards).

Per seed (one subprocess each, ``--jobs`` at a time), in-process (the loop of ``wolfpack
train --local``):

1. train; every ``--check-every`` (3,000) episodes the greedy joint policy (eq. 26, the
   Q-tables alone) runs Table 2's three tests;
2. at the end the greedy Q-tables play every held-out set of ``world/arenas/paper.eval.json``
   (unshaped task, evaluation only): ``tests`` (3), ``perturbed`` (30), ``random`` (100,
   210 mm rule, their own seed), and (``learn`` only: the evaluation's CPU) the same three
   in noisy worlds (``*-noisy``: sensor noise 10 mm, bearing noise 5 degrees).  Figures:
   delivered, mean steps of deliveries, collisions, step limits;
3. CPU seconds (``time.process_time``) of training with its checks, and of the evaluation.

Writes ``bench/out/arena_study.json`` (and the final snapshots in
``bench/out/arena_study/<config>-<seed>/``, which ``bench/arena_second_phase.py`` can use),
prints the tables in Markdown.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

from _children import run_child
from _machine import machine_info, machine_line

ROOT = Path(__file__).resolve().parent.parent
SPECS = ROOT / "deploy" / "specs"
OUT = ROOT / "bench" / "out" / "arena_study.json"
SNAPS = ROOT / "bench" / "out" / "arena_study"
# name: (spec file, [reward] overrides, default episodes)
CONFIGS = {
    "learn": ("arena-learn.toml", {}, 30_000),
    "control": ("arena-learn.toml", {"shaping": "none"}, 5_000),
    "paper": ("arena-paper.toml", {}, 5_000),
}
SETS = ("tests", "perturbed", "random", "tests-noisy", "perturbed-noisy", "random-noisy")
SEEDS = (10, 11, 12, 13, 14)  # fresh: the earlier studies used 0-4
CHECK_EVERY = 3_000


# -- one seed (in a child process) -------------------------------------------------------------
def study_spec(config: str, seed: int, episodes: int):
    from deploy.spec import load_spec

    file, reward, _ = CONFIGS[config]
    spec = load_spec(SPECS / file)
    return replace(
        spec,
        reward=replace(spec.reward, **reward),
        evaluation=replace(spec.evaluation, every=0),
    ).with_overrides(seed=seed, episodes=episodes, name=f"study-{config}-{seed}")


def evaluate_sets(spec, robots, sets=SETS) -> dict:
    """The greedy Q-tables (eq. 26) from every start of every held-out set: the evaluation
    phase's own loop and policies (what ``wolfpack up --evaluate`` plays), all starts of a
    set in lanes at once, the tables alone."""
    from agents.policy import Greedy
    from deploy.evaluation import evaluation_plan, evaluation_worlds
    from deploy.local import play
    from world.evaluation import EvaluationLoop

    env = spec.world.build(spec.world_seed())
    out = {}
    for name in sets:
        plan = evaluation_plan(spec, env, name, ("qtable",))
        loop = EvaluationLoop(evaluation_worlds(spec, plan), plan.starts, plan.methods)
        play(loop, robots, [Greedy(r) for r in robots])
        out[name] = summarise_rollouts(loop.episodes("qtable"))
    return out


def summarise_rollouts(rolls) -> dict:
    delivered = [r.delivered for r in rolls]
    steps = [r.steps for r in rolls if r.delivered]
    outcomes = [r.outcome for r in rolls]
    return {
        "starts": len(rolls),
        "delivered": sum(delivered),
        "delivered_each": delivered,
        "mean_steps": round(statistics.mean(steps), 1) if steps else None,
        "collisions": outcomes.count("collision"),
        "step_limit": outcomes.count("step-limit"),
    }


def run_seed(config: str, seed: int, episodes: int, check_every: int) -> dict:
    from agents.evaluate import greedy_rollout
    from deploy.local import make_robots, run_episodes

    spec = study_spec(config, seed, episodes)
    env = spec.world.build(spec.world_seed())
    check_env = spec.world.build(spec.world_seed())
    tests = check_env.evaluation_starts()["tests"]
    robots = make_robots(spec, env.n_actions, env.observation_space)
    outcomes: list[str] = []
    returns: list[float] = []
    shaped: list[float] = []
    checks: list[dict] = []
    steps = [0]
    cpu0, wall0 = time.process_time(), time.perf_counter()

    def on_episode(summary) -> None:
        outcomes.append(summary.outcome)
        steps[0] += summary.steps
        returns.append(sum(summary.returns))
        if summary.shaped_returns is not None:
            shaped.append(sum(summary.shaped_returns))
        done = summary.episode + 1
        if done % check_every == 0 or done == episodes:
            rolls = [greedy_rollout(check_env, robots, s) for s in tests]
            checks.append({"episode": done, "delivered": [r.delivered for r in rolls],
                           "steps": [r.steps for r in rolls],
                           "outcomes": [r.outcome for r in rolls]})  # fmt: skip
            recent = outcomes[-check_every:]
            counts = ", ".join(f"{o} {recent.count(o)}" for o in sorted(set(recent)))
            print(f"[{config} seed {seed}] episode {done}: {steps[0]:,} steps, "
                  f"{time.process_time() - cpu0:.0f} s CPU; last {len(recent)}: {counts}; "
                  f"tests {[r.outcome for r in rolls]}", file=sys.stderr, flush=True)  # fmt: skip

    run_episodes(env, robots, episodes, on_episode, shaping=spec.shaping())
    train_cpu = time.process_time() - cpu0
    train_wall = time.perf_counter() - wall0
    snap_dir = SNAPS / f"{config}-{seed}"
    snap_dir.mkdir(parents=True, exist_ok=True)
    for r in robots:
        (snap_dir / f"agent-{r.agent_id}.msgpack").write_bytes(r.snapshot())
    (snap_dir / "spec.toml").write_text(spec.to_toml())
    cpu1 = time.process_time()
    evaluation = evaluate_sets(spec, robots, SETS if config == "learn" else SETS[:3])
    eval_cpu = time.process_time() - cpu1
    print(f"[{config} seed {seed}] trained in {train_cpu:.0f} s CPU, evaluated in "
          f"{eval_cpu:.0f} s: " + ", ".join(f"{k} {v['delivered']}/{v['starts']}"
                                            for k, v in evaluation.items()),
          file=sys.stderr, flush=True)  # fmt: skip
    last = outcomes[-1000:]
    return {
        "config": config,
        "seed": seed,
        "episodes": episodes,
        "spec_digest": spec.digest(),
        "training_steps": steps[0],
        "train_cpu_seconds": round(train_cpu, 1),
        "train_wall_seconds": round(train_wall, 1),
        "eval_cpu_seconds": round(eval_cpu, 1),
        "outcomes": {o: outcomes.count(o) for o in sorted(set(outcomes))},
        "outcomes_last_1000": {o: last.count(o) for o in sorted(set(last))},
        "mean_return_last_1000": round(statistics.mean(returns[-1000:]), 3),
        "mean_shaped_return_last_1000": (
            round(statistics.mean(shaped[-1000:]), 3) if shaped else None
        ),
        "states": [r.learner.n_states for r in robots],
        "checks": checks,
        "evaluation": evaluation,
    }


def shared_run(job: dict) -> dict:
    """``run_seed(**job)``, computed once for all studies running at the same time: the first
    to start a (config, seed, episodes, check_every) claims it, the others wait for its
    result file (``bench/out/arena_study/<config>-<seed>/result-*.json``)."""
    d = SNAPS / f"{job['config']}-{job['seed']}"
    d.mkdir(parents=True, exist_ok=True)
    key = f"{job['episodes']}-{job['check_every']}"
    result, claim = d / f"result-{key}.json", d / f"running-{key}"
    if result.exists():
        return json.loads(result.read_text())
    try:
        os.close(os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        while not result.exists():
            time.sleep(5)
        return json.loads(result.read_text())
    r = run_seed(**job)
    tmp = result.with_suffix(".tmp")
    tmp.write_text(json.dumps(r))
    tmp.replace(result)
    return r


# -- the parent ----------------------------------------------------------------------------------
def child(job: dict) -> dict:
    return run_child(__file__, job)


def held(r: dict, last: int = 3) -> bool:
    """All three tests delivered at each of the last ``last`` checks."""
    checks = r["checks"][-last:]
    return len(checks) == last and all(all(c["delivered"]) for c in checks)


def first_all(r: dict) -> int | None:
    return next((c["episode"] for c in r["checks"] if all(c["delivered"])), None)


def _med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def _fmt(x, spec="g"):
    return "-" if x is None else format(x, spec)


def _noisy(ev: dict) -> str:
    if "tests-noisy" not in ev:
        return "not played"
    return ", ".join(str(ev[f"{k}-noisy"]["delivered"]) for k in ("tests", "perturbed", "random"))


def tables(results: list[dict], configs: list[str]) -> str:
    lines = []
    head = (
        "| config (episodes) | seed | tests /3 | perturbed /30 | random /100 | noisy: tests, "
        "perturbed, random | mean steps (tests, random) | collisions (perturbed, random) | "
        "checks: tests delivered every 3,000 episodes | 3/3 at last three checks | "
        "states / robot | CPU s: train, eval |"
    )
    lines += [head, "|---|---|---:|---:|---:|---|---|---|---|---|---:|---|"]
    for c in configs:
        rs = sorted((r for r in results if r["config"] == c), key=lambda r: r["seed"])
        if not rs:
            continue
        for r in rs:
            ev = r["evaluation"]
            checks = " ".join(str(sum(ch["delivered"])) for ch in r["checks"])
            lines.append(
                f"| {c} ({r['episodes']:,}) | {r['seed']} | {ev['tests']['delivered']} | "
                f"{ev['perturbed']['delivered']} | {ev['random']['delivered']} | "
                f"{_noisy(ev)} | {_fmt(ev['tests']['mean_steps'])}, "
                f"{_fmt(ev['random']['mean_steps'])} | {ev['perturbed']['collisions']}, "
                f"{ev['random']['collisions']} | {checks} | {'yes' if held(r) else 'no'} | "
                f"{max(r['states']):,} | {r['train_cpu_seconds']:.0f}, "
                f"{r['eval_cpu_seconds']:.0f} |"
            )

        def m(key, s, rs=rs):
            return _med([r["evaluation"][s][key] for r in rs if s in r["evaluation"]])

        n_held = sum(held(r) for r in rs)
        lines.append(
            f"| **{c} median** | {len(rs)} seeds | {_fmt(m('delivered', 'tests'))} | "
            f"{_fmt(m('delivered', 'perturbed'))} | {_fmt(m('delivered', 'random'))} | "
            f"{_fmt(m('delivered', 'tests-noisy'))}, {_fmt(m('delivered', 'perturbed-noisy'))}, "
            f"{_fmt(m('delivered', 'random-noisy'))} | {_fmt(m('mean_steps', 'tests'))}, "
            f"{_fmt(m('mean_steps', 'random'))} | {_fmt(m('collisions', 'perturbed'))}, "
            f"{_fmt(m('collisions', 'random'))} | first 3/3 at (median of seeds that got "
            f"there): {_fmt(_med([first_all(r) for r in rs]))} | {n_held}/{len(rs)} | "
            f"{_fmt(_med([max(r['states']) for r in rs]), ',.0f')} | "
            f"{_fmt(_med([r['train_cpu_seconds'] for r in rs]), '.0f')}, "
            f"{_fmt(_med([r['eval_cpu_seconds'] for r in rs]), '.0f')} |"
        )
    lines.append("")
    lines.append(
        "| config | seed | training episodes: collision / step limit / delivered (last 1,000) "
        "| mean return, unshaped (shaped), last 1,000 | training steps |"
    )
    lines.append("|---|---|---|---|---:|")
    for c in configs:
        for r in sorted((r for r in results if r["config"] == c), key=lambda r: r["seed"]):
            o = r["outcomes_last_1000"]
            n = sum(o.values()) or 1
            sh = r["mean_shaped_return_last_1000"]
            lines.append(
                f"| {c} | {r['seed']} | {100 * o.get('collision', 0) / n:.0f} % / "
                f"{100 * o.get('step-limit', 0) / n:.0f} % / "
                f"{100 * o.get('delivered', 0) / n:.1f} % | {r['mean_return_last_1000']:.2f}"
                f"{'' if sh is None else f' ({sh:.2f})'} | {r['training_steps']:,} |"
            )
    return "\n".join(lines)


def targets(results: list[dict]) -> str:
    rs = [r for r in results if r["config"] == "learn"]
    if not rs:
        return ""
    n = len(rs)
    all3 = sum(r["evaluation"]["tests"]["delivered"] == 3 and held(r) for r in rs)
    pert = _med([r["evaluation"]["perturbed"]["delivered"] for r in rs])
    rand = _med([r["evaluation"]["random"]["delivered"] for r in rs])
    cpu = _med([r["train_cpu_seconds"] for r in rs])
    worst = max(r["train_cpu_seconds"] for r in rs)
    eps = max(r["episodes"] for r in rs)

    def ok(b):
        return "met" if b else "MISSED"

    return "\n".join([
        f"- all three tests greedily on >= 4 of 5 seeds and at the last three checks: "
        f"{all3}/{n} seeds: {ok(all3 >= 4 * n / 5)}",
        f"- >= 60 % of the perturbed tests (median seed): {_fmt(pert)}/30 = "
        f"{100 * pert / 30:.0f} %: {ok(pert >= 18)}",
        f"- >= 60 % of the 100 random starts (median seed): {_fmt(rand)}/100: {ok(rand >= 60)}",
        f"- <= 30,000 episodes and 4 min CPU per seed: {eps:,} episodes, training CPU median "
        f"{cpu:.0f} s, worst {worst:.0f} s: {ok(eps <= 30_000 and worst <= 240)}",
    ])  # fmt: skip


def collect(out: Path) -> int:
    """Studies run side by side (sharing seeds' results, :func:`shared_run`): one file."""
    found: dict[tuple, dict] = {}
    runs = []
    for f in sorted(OUT.parent.glob("arena_study*.json")):
        if f.resolve() == out.resolve():
            continue
        saved = json.loads(f.read_text())
        runs.append({k: v for k, v in saved.items() if k != "results"} | {"file": f.name})
        for r in saved["results"]:
            found[(r["config"], r["seed"], r["episodes"])] = r
    for f in sorted(SNAPS.glob("*/result-*.json")):
        r = json.loads(f.read_text())
        found.setdefault((r["config"], r["seed"], r["episodes"]), r)
    results = sorted(found.values(), key=lambda r: (list(CONFIGS).index(r["config"]), r["seed"]))
    configs = [c for c in CONFIGS if any(r["config"] == c for r in results)]
    out.write_text(json.dumps({"runs": runs, "configs": configs, "results": results}, indent=1))
    print(tables(results, configs))
    print(targets(results))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", default="learn,paper,control",
                    help="comma-separated name[:episodes] (learn, control, paper)")  # fmt: skip
    ap.add_argument("--seeds", default=",".join(map(str, SEEDS)))
    ap.add_argument("--check-every", type=int, default=CHECK_EVERY)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="seeds 10, 11; 600 episodes each")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--table", action="store_true", help="print the tables of --out and stop")
    ap.add_argument("--collect", action="store_true",
                    help="merge every bench/out/arena_study*.json and finished seed result into "
                    "--out, print the tables")  # fmt: skip
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        job = json.loads(args.child)
        print(json.dumps(shared_run(job)))
        return 0
    if args.collect:
        return collect(args.out)
    if args.table:
        saved = json.loads(args.out.read_text())
        print(tables(saved["results"], saved["configs"]))
        print(targets(saved["results"]))
        return 0
    seeds = [10, 11] if args.quick else [int(s) for s in args.seeds.split(",")]
    configs, budget = [], {}
    for item in args.configs.split(","):
        name, _, n = item.partition(":")
        if name not in CONFIGS:
            ap.error(f"unknown configuration {name!r}; known: {list(CONFIGS)}")
        configs.append(name)
        budget[name] = 600 if args.quick else int(n or CONFIGS[name][2])
    check = 200 if args.quick else args.check_every
    jobs = [{"config": c, "seed": s, "episodes": budget[c], "check_every": check}
            for c in configs for s in seeds]  # fmt: skip
    before = machine_info()
    t0 = time.perf_counter()
    walls: dict[str, float] = {}
    loads: list[list[float]] = []
    results: list[dict] = []
    saved: dict = {}

    def save() -> None:  # after every finished seed: a study cut short keeps what it did
        saved.update({
            "command": " ".join(["python", "bench/arena_study.py", *sys.argv[1:]]),
            "configs": configs,
            "seeds": seeds,
            "budget": budget,
            "check_every": check,
            "jobs": args.jobs,
            "wall_seconds": round(time.perf_counter() - t0, 1),
            "wall_seconds_until_config_done": walls,
            "machine_before": before,
            "loadavg_at_each_seed_done": loads,
            "results": results,
        })  # fmt: skip
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(saved, indent=1))

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = [(j, pool.submit(child, j)) for j in jobs]
        for j, f in futures:
            results.append(f.result())
            walls[j["config"]] = round(time.perf_counter() - t0, 1)
            loads.append([round(x, 2) for x in os.getloadavg()])
            save()
    wall = time.perf_counter() - t0
    after = machine_info()
    saved["machine_after"] = after
    save()
    print(f"{len(jobs)} runs in {wall:.0f} s wall ({walls}); before: {machine_line(before)}; "
          f"after: load {after['loadavg']}")  # fmt: skip
    print(tables(results, configs))
    print(targets(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
