"""The guided second phase on the arena: after a first phase on Table 2's starts only, the
team keeps learning from random starts (a) plainly (WoLF-PHC as it is), (b) guided: in a
state its Q-table never visited a robot takes the kernel smoother's action (eqs. 16-21,
refitted on the current tables every ``--refit`` episodes) instead of a uniform random one,
and (c) from scratch (fresh tables, the same random starts); (d) ``guided-loop``, below.
The paper's Figure 1 promise, "avoid retraining", measured: episodes of the second phase
until the greedy team delivers from at least 70 % of the 100 held-out random starts.

Run from the project root, in the project's virtualenv::

    python bench/arena_guided.py                               # seeds 10-12, all variants
    python bench/arena_guided.py --seeds 10 --episodes 3000 --check 1000 --jobs 1

Per seed, the first phase is ``bench/arena_second_phase.py``'s (``arena-learn`` with
``starts = "tests"``, ``--first`` episodes), trained once and kept in ``bench/out/`` (the
learners' snapshots, random generators included, so every variant continues from the very
same state).  The second phase is ``arena-learn`` with ``starts = "random"`` (40 mm
clearance, shaping, ours as in the spec): the same start sequence (drawn from the seed and
the episode number) for every variant.  Plain and guided continue the first phase's learners
(epsilon has decayed to 0 there: they explore through pi and, in unvisited states, a random
action or the kernel's); scratch starts from Table 4's epsilon.

Every ``--check`` episodes (and at 0) the greedy team (eq. 26) plays the 100 held-out random
starts of ``world/arenas/paper.eval.json`` on the unshaped task: plain and scratch with the
tables alone, guided with the kernel answering the states the tables never visited (its use
in the paper), and the tables alone beside it.  A variant stops at the first check reaching
the target, or after ``--episodes``.  Guided exploration: with probability epsilon a
random action (as WoLF-PHC), otherwise the kernel's action for this robot (``ask =
"unvisited"``).  ``guided-loop`` (ours, not the paper's): the kernel also answers, in
training and at the checks, where the team's joint observation came back within the episode
(a loop in visited rows; ``kernel+loop`` of bench/arena_second_phase.py).  Writes
``bench/out/arena_guided.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

from _children import run_child, write_rows
from _machine import machine_info, machine_line
from arena_second_phase import first_phase_spec, rollout

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "arena_guided.json"
CACHE = ROOT / "bench" / "out" / "arena_guided"
VARIANTS = ("plain", "guided", "scratch", "guided-loop")
TARGET = 0.70
EARLY = 4000  # the summary also gives every variant's check at this many episodes


def second_phase_spec(seed: int, episodes: int):
    """``arena-learn`` from random starts only (the spec's 40 mm clearance), no checks."""
    spec = first_phase_spec(seed, episodes)
    from deploy.spec import load_spec

    learn = load_spec(ROOT / "deploy" / "specs" / "arena-learn.toml")
    world = replace(spec.world, starts="random", tests_share=None,
                    start_clearance=learn.world.start_clearance)  # fmt: skip
    return replace(spec, world=world).with_overrides(name=f"guided-{seed}")


def first_phase(seed: int, first: int) -> tuple[list, dict]:
    """The first phase's learners, trained once per seed and budget and kept as the
    learners' own snapshots (everything to resume exactly, the generators included)."""
    from deploy.local import make_robots, run_episodes
    from learner.registry import load_learner

    episodes = first
    stem = CACHE / f"first-{seed}-{episodes}"
    info_path = stem.with_suffix(".json")
    if info_path.exists():
        info = json.loads(info_path.read_text())
        snaps = [Path(f"{stem}-agent{i}.snapshot").read_bytes() for i in range(info["agents"])]
        return [load_learner(b) for b in snaps], info
    spec = first_phase_spec(seed, episodes)
    env = spec.world.build(spec.world_seed())
    robots = make_robots(spec, env.n_actions, env.observation_space)
    cpu = time.process_time()
    run_episodes(env, robots, episodes, shaping=spec.shaping())
    info = {"episodes": episodes, "cpu_seconds": round(time.process_time() - cpu, 1),
            "states": [r.learner.n_states for r in robots], "agents": len(robots)}  # fmt: skip
    stem.parent.mkdir(parents=True, exist_ok=True)
    for i, r in enumerate(robots):
        Path(f"{stem}-agent{i}.snapshot").write_bytes(r.snapshot())
    info_path.write_text(json.dumps(info))
    return [r.learner for r in robots], info


def fit_kernel(robots, space):
    from approximator.data import from_snapshots
    from approximator.models import build_model

    model = build_model("kernel")
    model.fit(from_snapshots({r.agent_id: r.snapshot() for r in robots}, space), space)
    return model


class Guide:
    """The kernel's action for a robot in a state its table never visited, one model for
    the team (refitted by :meth:`refit`), each answer kept until the next refit."""

    def __init__(self, robots, space, loops_of=None) -> None:
        self.robots, self.space = robots, space
        self.model, self.answers = None, {}
        self.asked = self.computed = 0
        self.fit_cpu = 0.0
        self.loops = None if loops_of is None else Loops(loops_of)

    def refit(self) -> None:
        t = time.process_time()
        self.model, self.answers = fit_kernel(self.robots, self.space), {}
        self.fit_cpu += time.process_time() - t

    def action(self, col: int, state: int) -> int:
        self.asked += 1
        acts = self.answers.get(state)
        if acts is None:
            import numpy as np

            obs = np.array([self.space.unindex(state)], dtype=np.int64)
            acts = self.answers[state] = self.model.act(obs)[0][0].tolist()
            self.computed += 1
        return int(acts[col])

    def wrap(self, robot) -> None:
        """Replace ``robot.learner.act`` (WoLF-PHC's behaviour policy, eq. 10's text) in
        unvisited states; visited states act as before."""
        learner, col, loops = robot.learner, robot.agent_id, self.loops
        plain_act = learner.act

        def act(state):
            if self.model is None or (
                learner.has_state(state) and (loops is None or not loops.repeating())
            ):
                return plain_act(state)
            rng = learner._rng
            if rng.random() < learner.epsilon:
                return rng.randrange(learner.n_actions)
            return self.action(col, state)

        learner.act = act

    def answer_of(self, col: int):
        """For :func:`arena_second_phase.rollout`: the model's action at an observation."""
        return lambda o: self.action(col, self.space.index(o))


class Loops:
    """Whether the team's joint observation has come back within the episode (``guided-loop``:
    the robots are told so, as ``kernel+loop`` in bench/arena_second_phase.py; not the paper's
    policy).  Counted once a tick, cleared at every reset of ``env``."""

    def __init__(self, env) -> None:
        from collections import Counter

        self.env, self.seen, self.tick, self.repeat = env, Counter(), -1, False
        reset = env.reset

        def counted_reset(*args, **kwargs):
            self.seen.clear()
            self.tick = -1
            return reset(*args, **kwargs)

        env.reset = counted_reset

    def repeating(self) -> bool:
        env = self.env
        if env.steps != self.tick:
            self.tick = env.steps
            joint = env.observations()
            self.seen[joint] += 1
            self.repeat = self.seen[joint] > 1
        return self.repeat


def check(play, robots, starts, guide=None) -> dict:
    answers = None if guide is None else [guide.answer_of(c) for c in range(len(robots))]
    loop_ask = guide is not None and guide.loops is not None
    rolls = [rollout(play, robots, s, k, answers, loop_ask=loop_ask)
             for k, s in enumerate(starts)]  # fmt: skip
    steps = [r["steps"] for r in rolls if r["delivered"]]
    return {
        "delivered": sum(r["delivered"] for r in rolls),
        "collisions": sum(r["outcome"] == "collision" for r in rolls),
        "mean_steps": round(statistics.mean(steps), 1) if steps else None,
    }


def run_variant(seed: int, variant: str, first: int, episodes: int, check_every: int,
                refit: int) -> dict:  # fmt: skip
    from collections import Counter

    from agents.policy import Learning
    from deploy.local import make_robots
    from deploy.local import play as play_episodes
    from world.episodes import Lockstep

    learners, first_info = first_phase(seed, first)
    spec = second_phase_spec(seed, episodes)
    env = spec.world.build(spec.world_seed())
    robots = make_robots(spec, env.n_actions, env.observation_space)
    if variant != "scratch":
        for r, learner in zip(robots, learners, strict=True):
            r.reset_to(learner)
    guide = None
    if variant.startswith("guided"):
        guide = Guide(robots, env.observation_space, env if variant == "guided-loop" else None)
        guide.refit()
        for r in robots:
            guide.wrap(r)
    play = spec.world.build(spec.world_seed())
    starts = play.evaluation_starts()["random"]
    curve, reached = [], None
    outcomes: Counter = Counter()
    shaping = spec.shaping()

    def on_ended(summaries) -> None:
        outcomes.update(s.outcome for s in summaries)

    cpu0 = time.process_time()
    train_cpu = check_cpu = 0.0
    done = 0
    while True:
        t = time.process_time()
        point = {"episodes": done, **check(play, robots, starts, guide)}
        if guide is not None:
            point["tables_alone"] = check(play, robots, starts)["delivered"]
        point["states"] = [r.learner.n_states for r in robots]
        check_cpu += time.process_time() - t
        curve.append(point)
        print(f"[seed {seed} {variant}] {done} episodes: {point['delivered']}/{len(starts)}",
              file=sys.stderr, flush=True)  # fmt: skip
        if point["delivered"] >= TARGET * len(starts):  # the first check to reach it
            reached = done
            break
        if done >= episodes:
            break
        block = min(check_every, episodes - done)
        t = time.process_time()
        # one block, in pieces of ``refit`` episodes when guided; episodes are numbered on
        # (start_episode), so the start sequence is one for every variant
        step = refit if guide is not None else block
        for k in range(done, done + block, step):
            n = min(step, done + block - k)
            loop = Lockstep(env, k + n, start_episode=k, shaping=shaping)
            play_episodes(loop, robots, [Learning(r) for r in robots], on_ended)
            if guide is not None:
                guide.refit()
        train_cpu += time.process_time() - t
        done += block
    return {
        "seed": seed,
        "variant": variant,
        "first_phase": first_info,
        "reached": reached,
        "curve": curve,
        "training_outcomes": dict(outcomes),
        "train_cpu_seconds": round(train_cpu, 1),
        "check_cpu_seconds": round(check_cpu, 1),
        "cpu_seconds": round(time.process_time() - cpu0, 1),
        "guide": None if guide is None else {
            "asked": guide.asked, "computed": guide.computed,
            "fit_cpu_seconds": round(guide.fit_cpu, 1)},
    }  # fmt: skip


def child(job: dict) -> dict:
    return run_child(__file__, job)


def table(rows: list[dict], episodes: int) -> str:
    out = [
        "| seed | variant | episodes to >= 70 % of 100 random starts | delivered at 0 | "
        "at the end (tables alone) | training episodes delivered | CPU s |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in sorted(rows, key=lambda r: (r["seed"], VARIANTS.index(r["variant"]))):
        last = r["curve"][-1]
        alone = f" ({last['tables_alone']})" if "tables_alone" in last else ""
        n = sum(r["training_outcomes"].values())
        share = f"{100 * r['training_outcomes'].get('delivered', 0) / n:.0f} %" if n else "-"
        reached = f"{r['reached']:,}" if r["reached"] is not None else f"> {episodes:,}"
        out.append(f"| {r['seed']} | {r['variant']} | {reached} | {r['curve'][0]['delivered']} | "
                   f"{last['delivered']}{alone} at {last['episodes']:,} | {share} | "
                   f"{r['cpu_seconds']:.0f} |")  # fmt: skip
    return "\n".join(out)


def summary(rows: list[dict]) -> str:
    """Per seed: episodes to the target of guided and scratch over plain's; then medians."""
    by = {(r["seed"], r["variant"]): r for r in rows}
    seeds = sorted({r["seed"] for r in rows})
    variants = [v for v in VARIANTS if any((s, v) in by for s in seeds)]

    def reached(s, v):
        r = by.get((s, v))
        return None if r is None else r["reached"]

    def fmt(x, cap):
        return f"> {cap:,}" if x is None else f"{x:,}"

    early = EARLY

    def at(s, v, e):
        r = by.get((s, v))
        hit = [p["delivered"] for p in r["curve"] if p["episodes"] == e] if r else []
        # a run that stopped at the target before ``e`` keeps its last check
        return hit[0] if hit else (r["curve"][-1]["delivered"] if r else None)

    out = ["| seed | " + " | ".join(variants) + " | guided / plain | guided / scratch | "
           + f"delivered at {early:,} ({', '.join(variants)}) |",
           "|---|" + "---:|" * (len(variants) + 2) + "---|"]  # fmt: skip
    for s in seeds:
        cap = max(p["episodes"] for v in variants if (s, v) in by for p in by[s, v]["curve"])
        e = {v: reached(s, v) for v in variants}

        def ratio(a, b, cap=cap):
            if a is None or b is None:
                return "< " + f"{a / cap:.2f}" if a is not None and b is None else "-"
            return f"{a / b:.2f}"

        out.append(f"| {s} | " + " | ".join(fmt(e[v], cap) for v in variants)
                   + f" | {ratio(e.get('guided'), e.get('plain'))}"
                   f" | {ratio(e.get('guided'), e.get('scratch'))} | "
                   + ", ".join(str(at(s, v, early)) for v in variants) + " |")  # fmt: skip

    def median(v):  # not reached counts as the longest (censored at the budget)
        xs = sorted((reached(s, v) for s in seeds if (s, v) in by),
                    key=lambda x: float("inf") if x is None else x)  # fmt: skip
        if len(xs) % 2 == 0:
            a, b = xs[len(xs) // 2 - 1], xs[len(xs) // 2]
            return None if a is None or b is None else (a + b) // 2
        return xs[len(xs) // 2]

    cap = max(p["episodes"] for r in rows for p in r["curve"])
    m = {v: median(v) for v in variants}
    out.append("| **median** | " + " | ".join(f"**{fmt(m[v], cap)}**" for v in variants) + " | "
               + (f"**{m['guided'] / m['plain']:.2f}**" if m.get("guided") and m.get("plain")
                  else "-") + " | "
               + (f"**{m['guided'] / m['scratch']:.2f}**" if m.get("guided") and m.get("scratch")
                  else "-") + " | " + ", ".join(
                   f"{statistics.median(at(s, v, early) for s in seeds if (s, v) in by):g}"
                   for v in variants) + " |")  # fmt: skip
    return "\n".join(out)


def plot(rows: list[dict], out: Path) -> None:
    sys.path.insert(0, str(ROOT))
    from viewer.plots import check_curves

    panels: dict = {}
    for r in sorted(rows, key=lambda r: (r["seed"], VARIANTS.index(r["variant"]))):
        panels.setdefault(f"seed {r['seed']}", {})[r["variant"]] = [
            (p["episodes"], p["delivered"]) for p in r["curve"]]  # fmt: skip
    check_curves(panels, out, target=100 * TARGET, ylabel="random starts delivered (/100)",
                 title="The arena's second phase from random starts after Table 2's: greedy "
                 "checks (guided: the kernel answers unvisited states)")  # fmt: skip
    print(f"wrote {out}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="10,11,12")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--first", type=int, default=6000, help="first-phase episodes")
    ap.add_argument("--episodes", type=int, default=15_000, help="second-phase episodes at most")
    ap.add_argument("--check", type=int, default=1500, help="episodes between greedy checks")
    ap.add_argument("--refit", type=int, default=500, help="guided: episodes between refits")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument(
        "--collect",
        nargs="+",
        type=Path,
        metavar="JSON",
        help="print the table of earlier outputs together (and write --out)",
    )
    ap.add_argument("--png", type=Path, help="also draw the checks per seed (a PNG)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.collect:
        parts = [json.loads(p.read_text()) for p in args.collect]
        rows = [r for part in parts for r in part["rows"]]
        if args.out != OUT:
            args.out.write_text(json.dumps({"parts": [
                {k: v for k, v in part.items() if k != "rows"} for part in parts],
                "rows": rows}, indent=1))  # fmt: skip
        print(summary(rows) + "\n\n" + table(rows, max(
            max(p["episodes"] for p in r["curve"]) for r in rows)))  # fmt: skip
        if args.png:
            plot(rows, args.png)
        return 0
    if args.child:
        job = json.loads(args.child)
        print(json.dumps(run_variant(**job) if "variant" in job else first_phase(**job)[1]))
        return 0
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = args.variants.split(",")
    before = machine_info()
    t0 = time.perf_counter()
    # the first phases first (one per seed, kept), so the variants never train them twice
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        list(pool.map(child, [{"seed": s, "first": args.first} for s in seeds]))
        jobs = [{"seed": s, "variant": v, "first": args.first, "episodes": args.episodes,
                 "check_every": args.check, "refit": args.refit}
                for s in seeds for v in variants]  # fmt: skip
        rows = list(pool.map(child, jobs))
    wall = time.perf_counter() - t0
    write_rows(args.out, __file__, wall, before, rows)
    print(f"{len(rows)} runs in {wall:.0f} s wall; {machine_line(before)}")
    print(summary(rows) + "\n\n" + table(rows, args.episodes))
    if args.png:
        plot(rows, args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
