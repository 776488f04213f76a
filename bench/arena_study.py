"""Study: does WoLF-PHC learn the Khepera arena (section 4.2), and what do the approximators
add from starts the Q-tables never saw?  Over seeds, per configuration.

Run from the project root, in the project's virtualenv::

    python bench/arena_study.py                                   # 5 seeds, both configurations
    python bench/arena_study.py --configs local --seeds 5 --episodes 3000
    python bench/arena_study.py --quick                           # 2 seeds, a few episodes
    python bench/arena_study.py --configs paper-penalty:1500 --methods qtable,qtable+escape \
        --out bench/out/arena_variants.json                       # no figures drawn (--out)

Per seed (one subprocess each, ``--jobs`` at a time), for each configuration:

1. Train ``arena-paper`` (Table 4; random starts) in-process, the loop of ``wolfpack train
   --local``; every ``--check-every`` episodes the greedy joint policy (eq. 26, Q-tables alone)
   runs Table 2's three tests.  Recorded: outcomes of training episodes, and the first check
   at which all three tests deliver ("training episodes until the three tests deliver").
2. At the end, ``wolfpack eval``'s own evaluation (:func:`deploy.evaluation.evaluate`) from
   the three tests and the 20 fixed random starts (Figures 10-12), with the Q-tables alone,
   the kernel and the MLP (the approximator's default modes, fitted in-process on the final
   snapshots; they answer the states a robot's table never visited).

Configurations: ``paper`` is the spec as it is (every robot observes the joint 16 values of
eq. 25); ``local`` gives each robot its own 8 values and its teammate's grasp flag; the
``-explore`` variants keep epsilon at 0.1 at least (Table 4's decay, 0.8 x 0.7^episode,
leaves no exploration after about 15 episodes); the ``-penalty`` ones also keep it and make a
collision cost -1 (``collision_reward``, ours: the paper rewards grasp and delivery only).
The three tests are also run with ``wolfpack eval``'s loop escape (a robot seeing an
observation again for the k-th time in an episode shifts its greedy action by k), reported
apart: it is not the paper's policy.

Writes ``bench/out/arena_study.json``, prints the tables, and draws
``docs/arena_learning.png`` (share of the three tests delivered per check) and, when any
greedy episode delivered, ``docs/arena_delivered.png`` (the first one found).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

from _machine import machine_info, machine_line

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "deploy" / "specs" / "arena-paper.toml"
OUT = ROOT / "bench" / "out" / "arena_study.json"
DOCS = ROOT / "docs"
# configuration: ([world] overrides, [learner] overrides)
CONFIGS = {
    "paper": ({}, {}),
    "local": ({"observation": "local"}, {}),
    "paper-explore": ({}, {"epsilon_min": 0.1}),
    "local-explore": ({"observation": "local"}, {"epsilon_min": 0.1}),
    # ours, not the paper's: a collision costs -1 (it still ends the episode), exploration kept
    "paper-penalty": ({"collision_reward": -1.0}, {"epsilon_min": 0.1}),
    "local-penalty": ({"observation": "local", "collision_reward": -1.0}, {"epsilon_min": 0.1}),
}
METHODS = ("qtable", "kernel", "mlp")
ESCAPE = "qtable+escape"  # the Q-tables with wolfpack eval's loop escape (not eq. 26)


# -- one seed (in a child process) -------------------------------------------------------------
def _spec(config: str, seed: int, episodes: int):
    from deploy.spec import load_spec

    spec = load_spec(SPEC)
    world, learner = CONFIGS[config]
    return replace(
        spec,
        world=replace(spec.world, **world),
        learner=replace(spec.learner, **learner),
        evaluation=replace(spec.evaluation, every=0),
    ).with_overrides(seed=seed, episodes=episodes, name=f"study-{config}-{seed}")


def training_delivery(config: str, seed: int, episodes: int) -> dict | None:
    """Replay a seed's training (the same spec and seed give the same run) keeping the
    world's frames, up to its first delivered training episode (an exploring policy, not a
    greedy one): the picture of a delivered path when no greedy episode delivered."""
    from deploy.local import make_robots
    from world.episodes import Lockstep

    spec = _spec(config, seed, episodes)
    env = spec.world.build(spec.world_seed())
    robots = make_robots(spec, env.n_actions, env.observation_space)
    loop = Lockstep(env, episodes)
    frames = [env.frame()]
    while not loop.finished:
        actions = [
            r.observe(v.observation, v.reward, v.terminated, v.truncated)
            for r, v in zip(robots, loop.views(), strict=True)
        ]
        summary = loop.advance(actions)
        if summary is None:
            frames.append(env.frame())
            continue
        if summary.delivered:
            return {"episode": summary.episode, "frames": frames, "scene": env.scene()}
        frames = [env.frame()]
    return None


def run_seed(
    config: str, seed: int, episodes: int, check_every: int, methods: list[str] | None = None
) -> dict:
    from agents.evaluate import greedy_rollout
    from approximator.data import from_snapshots
    from approximator.models import build_model
    from deploy.evaluation import ModelFallback, escape_rollout, evaluate
    from deploy.local import make_robots, run_episodes

    spec = _spec(config, seed, episodes)
    env = spec.world.build(spec.world_seed())
    check_env = spec.world.build(spec.world_seed())
    tests = check_env.evaluation_starts()["tests"]
    robots = make_robots(spec, env.n_actions, env.observation_space)
    outcomes: list[str] = []
    checks: list[dict] = []
    t0 = time.perf_counter()
    steps = [0]

    def on_episode(summary) -> None:
        outcomes.append(summary.outcome)
        steps[0] += summary.steps
        done = summary.episode + 1
        if done % check_every == 0:
            rolls = [greedy_rollout(check_env, robots, s) for s in tests]
            escaped = [escape_rollout(check_env, robots, s) for s in tests]
            checks.append(
                {
                    "episode": done,
                    "delivered": [r.delivered for r in rolls],
                    "steps": [r.steps for r in rolls],
                    "outcomes": [r.outcome for r in rolls],
                    "escape_delivered": [r.delivered for r in escaped],
                    "escape_steps": [r.steps for r in escaped],
                }
            )
            recent = outcomes[-check_every:]
            counts = ", ".join(f"{o} {recent.count(o)}" for o in sorted(set(recent)))
            print(f"[{config} seed {seed}] episode {done}: {steps[0]:,} steps, "
                  f"{time.perf_counter() - t0:.0f} s; last {check_every}: {counts}; "
                  f"tests {[r.outcome for r in rolls]}", file=sys.stderr, flush=True)  # fmt: skip

    run_episodes(env, robots, episodes, on_episode)
    train_seconds = time.perf_counter() - t0
    first_all = next((c["episode"] for c in checks if all(c["delivered"])), None)
    first_escape = next((c["episode"] for c in checks if all(c["escape_delivered"])), None)
    snaps = {r.agent_id: r.snapshot() for r in robots}
    print(f"[{config} seed {seed}] trained: {steps[0]:,} steps in {train_seconds:.0f} s; "
          "fitting and evaluating", file=sys.stderr, flush=True)  # fmt: skip
    t1 = time.perf_counter()

    evaluation: dict = {}
    delivered_frames = None
    methods = [*METHODS, ESCAPE] if methods is None else methods
    data = from_snapshots(snaps, env.observation_space)
    models = {}
    for method in [m for m in ("kernel", "mlp") if m in methods]:
        model = build_model(method)
        model.fit(data, env.observation_space)
        models[method] = model
    for set_name in ("tests", "random"):
        starts = list(check_env.evaluation_starts()[set_name])
        for method in methods:
            factory = None
            if method in models:
                cache: dict = {}

                def factory(agent_id, col, model=models[method], cache=cache):
                    return ModelFallback(model, col, cache)

            res = evaluate(check_env, snaps, method, starts, fallback_factory=factory,
                           escape=method == ESCAPE)  # fmt: skip
            d = res.to_dict()
            d.pop("fallback_failures", None)
            d["delivered_each"] = list(res.outcomes)
            evaluation[f"{set_name}/{method}"] = d
            if delivered_frames is None:
                for frames, ok in zip(res.paths, res.outcomes, strict=True):
                    if ok:
                        delivered_frames = {"set": set_name, "method": method, "frames": frames}
                        break
    print(f"[{config} seed {seed}] evaluated in {time.perf_counter() - t1:.0f} s",
          file=sys.stderr, flush=True)  # fmt: skip
    return {
        "config": config,
        "seed": seed,
        "episodes": episodes,
        "training_steps": steps[0],
        "train_seconds": round(train_seconds, 1),
        "outcomes": {o: outcomes.count(o) for o in sorted(set(outcomes))},
        "outcomes_last_500": {o: outcomes[-500:].count(o) for o in sorted(set(outcomes))},
        "states": [r.learner.n_states for r in robots],
        "checks": checks,
        "episodes_until_tests_deliver": first_all,
        "episodes_until_tests_deliver_escape": first_escape,
        "evaluation": evaluation,
        "delivered_frames": delivered_frames,
        "scene": env.scene(),
    }


# -- the parent ----------------------------------------------------------------------------------
def child(job: dict) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(job)]
    # the child's progress lines (stderr) go straight to ours
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"child {job} failed ({proc.returncode}), its stderr above")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def summarise(results: list[dict], configs: list[str]) -> str:
    lines = []
    lines.append(
        "| configuration | seeds | training episodes until the three tests deliver: greedy "
        "Q-tables (eq. 26) | with the loop escape | training episodes: collision / step limit "
        "/ delivered (last 500) | states per robot | training steps, seconds per seed (median) |"
    )
    lines.append("|---|---:|---|---|---|---:|---|")
    for c in configs:
        rs = [r for r in results if r["config"] == c]
        first = _median_first([r["episodes_until_tests_deliver"] for r in rs], rs[0]["episodes"])
        first_escape = _median_first(
            [r["episodes_until_tests_deliver_escape"] for r in rs], rs[0]["episodes"]
        )
        last = [r["outcomes_last_500"] for r in rs]
        tot = {k: sum(x.get(k, 0) for x in last) for k in ("collision", "step-limit", "delivered")}
        n = sum(tot.values()) or 1
        states = statistics.median(max(r["states"]) for r in rs)
        share = {k: 100 * v / n for k, v in tot.items()}
        lines.append(
            f"| {c} ({rs[0]['episodes']} episodes) | {len(rs)} | {first} | {first_escape} | "
            f"{share['collision']:.0f} % / "
            f"{share['step-limit']:.0f} % / {share['delivered']:.1f} % | {states:,.0f} | "
            f"{statistics.median(r['training_steps'] for r in rs):,.0f} in "
            f"{statistics.median(r['train_seconds'] for r in rs):.0f} s |"
        )
    lines.append("")
    lines.append(
        "| configuration | starts | method | delivered (all seeds) | per seed | mean steps of "
        "deliveries | steps answered by the approximator |"
    )
    lines.append("|---|---|---|---:|---|---:|---:|")
    for c in configs:
        rs = [r for r in results if r["config"] == c]
        for set_name in ("tests", "random"):
            for m in (*METHODS, ESCAPE):
                ev = [r["evaluation"][f"{set_name}/{m}"] for r in rs
                      if f"{set_name}/{m}" in r["evaluation"]]  # fmt: skip
                if not ev:  # not evaluated (--methods)
                    continue
                delivered = sum(e["delivered"] for e in ev)
                total = sum(e["starts"] for e in ev)
                per = ", ".join(str(e["delivered"]) for e in ev)
                means = [e["mean_steps"] for e in ev if e["mean_steps"] is not None]
                share = statistics.mean(e["approximator_share"] for e in ev)
                mean = f"{statistics.mean(means):.0f}" if means else "-"
                lines.append(
                    f"| {c} | {set_name} | {m} | {delivered}/{total} "
                    f"({100 * delivered / total:.0f} %) | {per} | {mean} | {100 * share:.0f} % |"
                )
    return "\n".join(lines)


def _median_first(firsts: list, episodes: int) -> str:
    got = sorted(f for f in firsts if f is not None)
    if not got:
        return f"never within {episodes} (0/{len(firsts)} seeds)"
    return f"{statistics.median(got):g} ({len(got)}/{len(firsts)} seeds)"


def plot(results: list[dict], configs: list[str]) -> list[Path]:
    try:
        from viewer.plots import _pyplot, _save, arena_episode
    except ImportError:
        return []
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=110)
    for c in configs:
        rs = [r for r in results if r["config"] == c]
        if not rs or not rs[0]["checks"]:
            continue
        xs = [ch["episode"] for ch in rs[0]["checks"]]
        for key, style in (("delivered", "-"), ("escape_delivered", ":")):
            ys = [statistics.mean(sum(r["checks"][k][key]) / 3 for r in rs) for k in range(len(xs))]
            label = f"{c} ({len(rs)} seeds)" + (", loop escape" if style == ":" else "")
            ax.plot(xs, ys, ls=style, lw=1.6, marker=".", label=label)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("Table 2's tests delivered (greedy Q-tables)")
    ax.set_title("Khepera arena: WoLF-PHC (Table 4), random training starts")
    ax.legend(fontsize=8)
    out = [_save(plt, fig, DOCS / "arena_learning.png")]
    for r in results:
        d = r.get("delivered_frames")
        if d:
            title = (f"{r['config']}, seed {r['seed']}: delivered from a {d['set']} start "
                     f"({d['method']}), {len(d['frames']) - 1} steps")  # fmt: skip
            out.append(arena_episode(r["scene"], d["frames"], DOCS / "arena_delivered.png",
                                     title=title))  # fmt: skip
            break
    return out


def replot() -> None:
    saved = json.loads(OUT.read_text())
    results = saved["results"]
    configs = list(dict.fromkeys(r["config"] for r in results))
    for path in plot(results, configs):
        print(f"drawn: {path}")
    if any(
        any(e["delivered"] for e in r["evaluation"].values() if "delivered" in e) for r in results
    ):
        print("a greedy episode delivered: run the study itself to draw it")
        return
    for r in results:  # the first seed, in run order, with a delivered training episode
        if not r["outcomes"].get("delivered"):
            continue
        job = {"task": "training-delivery", "config": r["config"], "seed": r["seed"],
               "episodes": r["episodes"]}  # fmt: skip
        got = child(job)
        from viewer.plots import arena_episode

        title = (f"{r['config']}, seed {r['seed']}: training episode {got['episode']} "
                 f"(exploring), delivered in {len(got['frames']) - 1} steps")  # fmt: skip
        out = arena_episode(got["scene"], got["frames"], DOCS / "arena_delivered.png", title=title)
        print(f"drawn: {out}")
        return
    print("no training episode delivered either: no picture")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", default=",".join(CONFIGS),
                   help=f"of {list(CONFIGS)}, each optionally with its own episode budget "
                   "(local:1500)")  # fmt: skip
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--episodes", type=int, default=2000)
    p.add_argument("--check-every", type=int, default=100)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--methods", default=",".join((*METHODS, ESCAPE)),
                   help=f"evaluated at the end, of {[*METHODS, ESCAPE]} (kernel and MLP on "
                   "the joint state cost minutes per seed)")  # fmt: skip
    p.add_argument(
        "--out",
        type=Path,
        default=OUT,
        help="raw results (JSON), rewritten after every finished seed",
    )
    p.add_argument("--quick", action="store_true")
    p.add_argument("--replot", action="store_true",
                   help=f"redraw from {OUT.relative_to(ROOT)}: the learning plot, and when "
                   "no greedy episode delivered, the first delivered training episode "
                   "(replayed)")  # fmt: skip
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        job = json.loads(args.child)
        task = training_delivery if job.pop("task", None) == "training-delivery" else run_seed
        print(json.dumps(task(**job)))
        return
    if args.replot:
        replot()
        return
    if args.quick:
        args.seeds, args.episodes, args.check_every = 2, 20, 10
    # "local:1500" gives that configuration its own episode budget
    parts = [x.partition(":") for x in args.configs.split(",")]
    budgets = {c: int(n or args.episodes) for c, _, n in parts}
    configs = list(budgets)
    if unknown := set(configs) - set(CONFIGS):
        p.error(f"unknown configurations {sorted(unknown)}, of {list(CONFIGS)}")
    methods = args.methods.split(",")
    if unknown := set(methods) - {*METHODS, ESCAPE}:
        p.error(f"unknown methods {sorted(unknown)}, of {[*METHODS, ESCAPE]}")
    jobs = [
        {
            "config": c,
            "seed": s,
            "episodes": budgets[c],
            "check_every": args.check_every,
            "methods": methods,
        }
        for c in configs
        for s in range(args.seeds)
    ]
    machine = machine_info()
    t0 = time.perf_counter()
    results = []
    args.out.parent.mkdir(parents=True, exist_ok=True)

    def save(table: str | None) -> None:
        slim = [{k: v for k, v in r.items() if k not in ("delivered_frames", "scene")}
                for r in results]  # fmt: skip
        args.out.write_text(json.dumps({"machine": machine, "args": vars(args) | {"out": str(
            args.out)}, "complete": table is not None, "results": slim, "table": table},
            indent=1))  # fmt: skip

    with ThreadPoolExecutor(args.jobs) as pool:
        for r in pool.map(child, jobs):
            results.append(r)
            save(None)
            print(f"  {r['config']} seed {r['seed']}: until tests deliver "
                  f"{r['episodes_until_tests_deliver']}, outcomes {r['outcomes']}, "
                  f"{r['train_seconds']} s ({time.perf_counter() - t0:.0f} s)",
                  flush=True)  # fmt: skip
    table = summarise(results, configs)
    print(f"\nmachine: {machine_line(machine)}; {time.perf_counter() - t0:.0f} s, {args.jobs} jobs")
    print(table)
    save(table)
    if args.out != OUT:  # docs/'s figures are the default run's
        return
    for path in plot(results, configs):
        print(f"drawn: {path}")


if __name__ == "__main__":
    main()
