"""The hybrid the paper is about (Figure 1, "avoid retraining"), measured: a second learning
phase from random bottom-row starts in which the approximator answers the states the
Q-tables do not know while the tables keep learning, against plain continued WoLF-PHC and
against retraining from scratch on random bottom-row starts (plain and guided).

Per seed: a first phase of ``grid-paper-trace`` (``--first`` episodes from the layout's
start), then up to ``--episodes`` second-phase episodes from bottom-row start pairs drawn
from a generator seeded by the run seed (the same draws for every variant).  Every
``--check`` episodes the greedy team is evaluated from all 56 bottom-row pairs (guided
variants with the approximator answering what the tables do not know, plain variants with
the tables alone; a check gives up after 100 steps).  Reported: the episodes until the
greedy team first delivers from at least 95 % of the pairs, and the mean ratio of its paths
to the exact optimum then.

Guided variants refit the kernel every ``--refit`` episodes on the current tables; a guided
robot in a state its table does not know takes the approximator's action (with probability
1 - epsilon; otherwise it explores as WoLF-PHC does).  ``warm`` variants are guided and
also start every new Q-table row from the kernel's smoothed Q-vector (q mode) instead of 0.

    python bench/second_phase.py [--seeds 10] [--workers 2] [--kernel JSON] [--ask unvisited]
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _machine import machine_info, machine_line  # noqa: E402

KERNEL = {
    "mode": "q",
    "bandwidth": 1.0,
    "other_weight": 0.3,
    "element_weights": [1, 1, 3],
    "samples": "informed",
}
ASK = "uninformed"
VARIANTS = ("guided", "plain", "scratch-plain", "scratch-guided", "warm", "scratch-warm")
TARGET = 0.95
CHECK_STEPS = 100  # a greedy check gives up after this many steps (the optima are 8-20)


def _fit(robots, env, kernel):
    from approximator.data import from_snapshots
    from approximator.models import build_model

    data = from_snapshots({r.agent_id: r.snapshot() for r in robots}, env.observation_space)
    model = build_model("kernel", kernel)
    model.fit(data, env.observation_space)
    return model


def _guide(robot, holder: dict):
    """Wrap the robot's learner.act: in a state the table does not know, take the model's
    action unless the learner explores (its own generator decides, as in eq. 10's text)."""
    learner, space = robot.learner, robot.space
    plain_act = learner.act

    def act(state):
        model = holder.get("model")
        if model is None or robot.knows(state):
            return plain_act(state)
        if learner._rng.random() < learner.epsilon:
            return learner._rng.randrange(learner.n_actions)
        key = state
        cache = holder.setdefault("cache", {})
        if key not in cache:
            cache[key] = model.act([space.unindex(state)])[0][0]
        return int(cache[key][robot.agent_id])

    learner.act = act


def _warm_start(robot, holder: dict) -> None:
    """New Q-table rows start from the kernel's smoothed Q-vector of this agent (q mode)
    instead of zeros; learning then goes on as usual."""
    space, col = robot.space, robot.agent_id

    def prior(state):
        model = holder.get("model")
        if model is None:
            return [0.0] * robot.learner.n_actions
        return model.outputs([space.unindex(state)])[0, col].tolist()

    robot.learner.prior = prior


def _evaluate(env, robots, starts, model, optima):
    from agents.evaluate import greedy_rollout
    from deploy.evaluation import ModelFallback
    from deploy.starts import start_state
    from world.grid import optimal_steps

    cache: dict = {}
    for col, r in enumerate(robots):
        r.fallback = ModelFallback(model, col, cache) if model is not None else None
    ok, ratios = 0, []
    for s in starts:
        roll = greedy_rollout(env, robots, s)
        if roll.delivered:
            ok += 1
            if s not in optima:
                optima[s] = optimal_steps(env.layout, env.n_agents, start_state(env.layout, s))
            ratios.append(roll.steps / optima[s])
    for r in robots:
        r.fallback = None
    return ok / len(starts), (statistics.mean(ratios) if ratios else None)


def one(job: tuple) -> dict:
    from deploy.local import make_robots, train_local
    from deploy.spec import load_spec
    from world.grid import GridTransport, bottom_row_starts

    seed, variant, first, episodes, check, refit, kernel, ask = job
    spec = load_spec(ROOT / "deploy" / "specs" / "grid-paper-trace.toml")
    spec = spec.with_overrides(seed=seed, episodes=first, name=f"phase2-{seed}")
    env = spec.world.build(spec.world_seed())
    if variant.startswith("scratch"):
        robots = make_robots(spec, env.n_actions, env.observation_space)
    else:
        robots = train_local(spec).robots
    for r in robots:
        r.ask = ask
    warm = variant.endswith("warm")
    guided = variant.endswith("guided") or warm
    holder: dict = {}
    if guided:
        for r in robots:
            _guide(r, holder)
    if warm:
        for r in robots:
            _warm_start(r, holder)
    starts = bottom_row_starts(env.layout, env.n_agents)
    check_env = GridTransport(env.layout, env.n_agents, max_steps=CHECK_STEPS)
    draw = random.Random(seed * 7919 + 1)  # the same start sequence for every variant
    optima: dict = {}
    curve, reached, ratio_at = [], None, None
    t0 = time.perf_counter()

    def refresh():
        if guided and robots[0].learner.n_states:
            holder["model"] = _fit(robots, env, kernel)
            holder["cache"] = {}

    refresh()
    for ep in range(episodes + 1):
        if ep % check == 0:
            rate, ratio = _evaluate(check_env, robots, starts, holder.get("model"), optima)
            curve.append((ep, rate, ratio))
            if reached is None and rate >= TARGET:
                reached, ratio_at = ep, ratio
                break
        if ep == episodes:
            break
        obs = env.reset(draw.choice(starts))
        rewards, term, trunc = (0.0,) * len(robots), False, False
        while True:
            acts = [r.observe(obs, rw, term, trunc) for r, rw in zip(robots, rewards, strict=True)]
            if term or trunc:
                break
            res = env.step(acts)
            obs, rewards, term, trunc = res.observation, res.rewards, res.terminated, res.truncated
        if guided and (ep + 1) % refit == 0:
            refresh()
    return {
        "seed": seed,
        "variant": variant,
        "reached": reached,
        "ratio_at": ratio_at,
        "final_rate": curve[-1][1],
        "final_ratio": curve[-1][2],
        "curve": curve,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=1)
    p.add_argument("--first", type=int, default=150, help="first-phase episodes")
    p.add_argument("--episodes", type=int, default=300, help="second-phase episodes at most")
    p.add_argument("--check", type=int, default=5)
    p.add_argument("--refit", type=int, default=10)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--kernel", type=json.loads, default=KERNEL, help="kernel options (JSON)")
    p.add_argument("--ask", choices=["unvisited", "uninformed"], default=ASK)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "second_phase.json")
    args = p.parse_args(argv)
    m0 = machine_info()
    t0 = time.perf_counter()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    variants = args.variants.split(",")
    jobs = [
        (s, v, args.first, args.episodes, args.check, args.refit, args.kernel, args.ask)
        for v in variants
        for s in seeds
    ]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        runs = list(pool.map(one, jobs))
    print(
        f"second phase on grid-paper-trace, seeds {seeds[0]}-{seeds[-1]}, first phase "
        f"{args.first} episodes, at most {args.episodes} more, check every {args.check}, "
        f"refit every {args.refit}; kernel {json.dumps(args.kernel)}, ask {args.ask}; "
        f"{time.perf_counter() - t0:.0f} s; {machine_line(m0)}"
    )
    print(
        "| variant | episodes to >= 95 % of pairs (median; seeds reaching) | range | "
        "ratio to optimum then (median) | delivered at the end (median) |"
    )
    print("|---|---:|---|---:|---:|")
    summary = {}
    for v in variants:
        rs = [r for r in runs if r["variant"] == v]
        hit = [r["reached"] for r in rs if r["reached"] is not None]
        # a seed that never reaches the target counts as more than the budget
        med = statistics.median(
            [r["reached"] if r["reached"] is not None else float("inf") for r in rs]
        )
        ratios = [r["ratio_at"] for r in rs if r["ratio_at"]]
        summary[v] = {
            "median_episodes": med,
            "reached": len(hit),
            "seeds": len(rs),
            "range": [min(hit), max(hit)] if hit else None,
            "ratio_median": statistics.median(ratios) if ratios else None,
            "final_rate_median": statistics.median(r["final_rate"] for r in rs),
        }
        s = summary[v]
        med_s = f"{med:g}" if med != float("inf") else f"> {args.episodes}"
        rng = f"{s['range'][0]}-{s['range'][1]}" if s["range"] else "-"
        ratio = f"{s['ratio_median']:.2f}" if s["ratio_median"] else "-"
        print(
            f"| {v} | {med_s} ({s['reached']}/{s['seeds']}) | {rng} | {ratio} | "
            f"{100 * s['final_rate_median']:.0f} % |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"summary": summary, "runs": runs}, indent=1, default=str) + "\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
