"""The paper's second-phase test, measured over many training seeds (section 4.1, Figs. 6-7).

For every seed: train ``grid-paper-trace`` in-process (first phase only, from the layout's
start), then evaluate the greedy Q-tables from every bottom-row start pair with each method
answering the states a table does not know.  Methods:

* ``qtable``        the tables alone (action 0 where a state was never visited);
* ``kernel-paper``  eq. 18 regressing action indices, the paper's bandwidth (eq. 21);
* ``kernel-vote``   one-hot vote, sigma 0.5;
* ``kernel-q``      Q-vector regression, sigma 0.5;
* ``kernel-ours``   Q-vector regression on the informed samples (Q row not constant), sigma
                    1, other agents' elements weighted 0.3, grasp elements 3, and robots also
                    asking where their table's Q row is still constant;
* ``mlp-paper``     eq. 22 with Table 2's network, per-sample gradient descent, 23 epochs;
* ``mlp-ours``      softmax heads, Adam, early stopping, informed samples, asking as above;
* ``... + escape``  the same with the loop escape of ``deploy.evaluation`` (not the paper's
                    greedy policy: a robot seeing a joint state again shifts its action).

The ``ours`` settings were chosen by looking at seed 0 only; the table reports seeds 1..N.
Run from the project root::

    python bench/approximator_study.py [--seeds 10] [--episodes 150] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _machine import machine_info, machine_line  # noqa: E402

OURS_KERNEL = {
    "mode": "q",
    "bandwidth": 1.0,
    "other_weight": 0.3,
    "element_weights": [1, 1, 3],
    "samples": "informed",
}
METHODS = {  # name: (method, options, ask, loop escape)
    "qtable": (None, None, "unvisited", False),
    "kernel-paper": ("kernel", {"mode": "paper", "bandwidth": "paper"}, "unvisited", False),
    "kernel-vote": ("kernel", {"mode": "vote", "bandwidth": 0.5}, "unvisited", False),
    "kernel-q": ("kernel", {"mode": "q", "bandwidth": 0.5}, "unvisited", False),
    "kernel-ours": ("kernel", OURS_KERNEL, "uninformed", False),
    "mlp-paper": ("mlp", {"mode": "paper"}, "unvisited", False),
    "mlp-ours": ("mlp", {"mode": "ours"}, "uninformed", False),
    "qtable + escape": (None, None, "unvisited", True),
    "kernel-ours + escape": ("kernel", OURS_KERNEL, "uninformed", True),
    "mlp-ours + escape": ("mlp", {"mode": "ours"}, "uninformed", True),
}


def one_seed(job: tuple[int, int]) -> dict:
    from approximator.data import from_snapshots, informed
    from approximator.models import build_model
    from deploy.evaluation import ModelFallback, evaluate
    from deploy.local import train_local
    from deploy.spec import load_spec
    from world.grid import bottom_row_starts

    seed, episodes = job
    spec = load_spec(ROOT / "deploy" / "specs" / "grid-paper-trace.toml")
    spec = spec.with_overrides(seed=seed, episodes=episodes, name=f"study-{seed}")
    run = train_local(spec)
    env = spec.world.build(spec.world_seed())
    snaps = {r.agent_id: r.snapshot() for r in run.robots}
    data = from_snapshots(snaps, env.observation_space)
    starts = bottom_row_starts(env.layout, env.n_agents)
    optima: dict = {}
    out = {"seed": seed, "samples": data.n_samples, "methods": {}}
    models: dict = {}
    for name, (method, options, ask, escape) in METHODS.items():
        factory, fit_s = None, 0.0
        key = (method, json.dumps(options, sort_keys=True), ask)
        if method is not None and key in models:
            model, fit_s = models[key]
            cache: dict = {}

            def factory(a, c, model=model, cache=cache):
                return ModelFallback(model, c, cache)

        elif method is not None:
            model = build_model(method, options)
            d = informed(data) if method == "mlp" and ask == "uninformed" else data
            fit_s = model.fit(d, env.observation_space).seconds
            models[key] = (model, fit_s)
            cache = {}

            def factory(a, c, model=model, cache=cache):
                return ModelFallback(model, c, cache)

        res = evaluate(
            env, snaps, name, starts, fallback_factory=factory, ask=ask, optima=optima,
            escape=escape,
        )  # fmt: skip
        out["methods"][name] = {**res.to_dict(), "fit_seconds": round(fit_s, 2)}
    return out


def summarise(runs: list[dict]) -> dict:
    out = {}
    for name in METHODS:
        rates = [r["methods"][name]["success_rate"] for r in runs]
        ratios = [
            r["methods"][name]["mean_ratio"] for r in runs if r["methods"][name]["mean_ratio"]
        ]
        share = [r["methods"][name]["approximator_share"] for r in runs]
        within = [r["methods"][name]["within_2x"] for r in runs]
        out[name] = {
            "median": statistics.median(rates),
            "mean": statistics.mean(rates),
            "min": min(rates),
            "max": max(rates),
            "ratio_median": statistics.median(ratios) if ratios else None,
            "share_median": statistics.median(share),
            "seeds_at_80": sum(1 for x in rates if x >= 0.8),
            "within_2x_median": statistics.median(within),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=1)
    p.add_argument("--episodes", type=int, default=150)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "approximator_study.json")
    args = p.parse_args(argv)
    m0 = machine_info()
    t0 = time.perf_counter()
    jobs = [(s, args.episodes) for s in range(args.first_seed, args.first_seed + args.seeds)]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        runs = list(pool.map(one_seed, jobs))
    summary = summarise(runs)
    print(
        f"grid-paper-trace, first phase only ({args.episodes} episodes), seeds "
        f"{jobs[0][0]}-{jobs[-1][0]}, all 56 bottom-row start pairs; "
        f"{time.perf_counter() - t0:.0f} s; {machine_line(m0)}"
    )
    print(
        "| method | delivered (median over seeds) | mean | range | seeds >= 80 % | "
        "delivered within 2x the optimum (median) | ratio to optimum (median) | "
        "steps answered by the approximator |"
    )
    print("|---|---:|---:|---|---:|---:|---:|---:|")
    for name, s in summary.items():
        ratio = f"{s['ratio_median']:.2f}" if s["ratio_median"] else "-"
        print(
            f"| {name} | {100 * s['median']:.1f} % | {100 * s['mean']:.1f} % | "
            f"{100 * s['min']:.0f}-{100 * s['max']:.0f} % | {s['seeds_at_80']}/{len(runs)} | "
            f"{100 * s['within_2x_median']:.1f} % | {ratio} | {100 * s['share_median']:.0f} % |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"summary": summary, "runs": runs}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
