"""One run of a study: a cell's spec with one seed, trained in this process, its checks
measured.  A pure function of its job (spec text, seed, budget, checks), so a worker process
anywhere computes the same rows.

* **First phase** (``[first_phase]``): training as ``wolfpack train --local`` trains (the same
  lockstep, robots and random draws: the snapshots are the same), with a greedy check (eq. 26,
  the tables alone) from the check starts every ``every`` episodes and after the last.  Row
  ``first-phase``: episodes to the first check that delivers from every check start
  (``first_delivery``), the episode from which every later check does (``stable_from``), the
  final check's delivered starts, mean steps, path / exact optimum (``final_ratio``; a start
  not delivered counts at its step limit) and efficiency (optimum / steps, 0 if not
  delivered; delivered or not where the world has no optimum), training deliveries and CPU.
  Its curve (every check) goes with the result for sample-efficiency plots.
* **Second phase** (``[second_phase]``): the final tables play every start of each set, per
  method (the tables alone, or a model fitted on the final snapshots answering the states a
  table does not know) and per evaluation policy (:mod:`agents.choice`): the evaluation
  phase's own loop and policies in lanes (what ``wolfpack eval`` and ``up --evaluate`` play).
  Row ``second-phase``: delivered, delivered within 2x the optimum, mean steps and ratio, the
  share of steps the approximator answered.
"""

from __future__ import annotations

import hashlib
import json
import statistics
import tempfile
import time
from pathlib import Path

FIRST = "first-phase"
SECOND = "second-phase"


class LoopCut:
    """A grid world for greedy plays, cut short where the result is already known: a team
    acting deterministically on what it sees (greedy, eq. 26, with or without a model's
    answers, without the loop escape) that brings the world back to a state of this episode
    repeats itself until the step limit, so the episode ends there at once with what the
    limit would have given (not delivered, ``max_steps`` steps).  On the grid the joint
    observation is the whole state (cells and grasps; the target moves only with all its
    holders, so it is where they are or where it started) and steps are deterministic; the
    arena's observation is not its state, so only the grid is cut (:func:`cut_loops`)."""

    def __init__(self, env) -> None:
        self.env = env
        self._seen: set = set()
        self._cut = False

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, start=None, *, episode=None):
        joint = self.env.reset(start, episode=episode)
        self._seen = {joint}
        self._cut = False
        return joint

    def step(self, actions):
        res = self.env.step(actions)
        if res.terminated or res.truncated:
            return res
        seen = self._seen
        if res.observation in seen:
            self._cut = True
            return res._replace(truncated=True)
        seen.add(res.observation)
        return res

    @property
    def steps(self) -> int:
        return self.env.max_steps if self._cut else self.env.steps

    @property
    def outcome(self):
        from world.base import STEP_LIMIT

        return STEP_LIMIT if self._cut else self.env.outcome


def cut_loops(env):
    """``env`` wrapped in :class:`LoopCut` where that is exact (the grid), else itself."""
    return LoopCut(env) if env.kind == "grid" else env


def job_key(spec_text: str, seed: int, episodes: int, checks: dict) -> str:
    """What a run's result is a function of (a result file is reused only under its key)."""
    blob = json.dumps([spec_text, seed, episodes, checks], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def run_job(job: dict) -> dict:
    """``job``: ``cell``, ``spec_text``, ``seed``, ``episodes``, ``checks``
    (``study.design.Study.checks``).  Returns the run's result: its rows, curve and costs."""
    from deploy.spec import load_spec

    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "spec.toml"
        p.write_text(job["spec_text"])
        spec = load_spec(p)
    spec = spec.with_overrides(
        seed=job["seed"], episodes=job["episodes"], name=f"{spec.run.name}-s{job['seed']}"[:100]
    )
    wall0, cpu0 = time.perf_counter(), time.process_time()
    checks = job["checks"]
    robots, first_row, curve = train(spec, checks.get("first_phase"))
    rows = [first_row]
    if checks.get("second_phase"):
        rows += second_phase(spec, robots, checks["second_phase"])
    return {
        "cell": job["cell"],
        "seed": job["seed"],
        "key": job_key(job["spec_text"], job["seed"], job["episodes"], checks),
        "rows": rows,
        "curve": curve,
        "wall_seconds": round(time.perf_counter() - wall0, 3),
        "cpu_seconds": round(time.process_time() - cpu0, 3),
    }


# -- the first phase ---------------------------------------------------------------------------
def train(spec, first: dict | None):
    """Train ``spec`` as ``deploy.local.train_local`` does, checking greedily from the check
    starts every ``first['every']`` episodes; (robots, the first-phase row, the curve)."""
    from agents.evaluate import greedy_rollout
    from deploy.local import make_robots, run_episodes
    from deploy.starts import start_set

    replicas = spec.world.build_replicas(spec.world_seed())
    env = replicas[0]
    check_env = cut_loops(spec.world.build(spec.world_seed()))
    robots = make_robots(spec, env.n_actions, env.observation_space)
    episodes = spec.run.episodes
    every = first["every"] if first else 0
    if first is None or first["starts"] == "reference":
        starts = [check_env.reference_start()]
    else:
        starts = start_set(check_env, first["starts"], seed=spec.run.seed)
    optima = [check_env.optimal_steps(s) for s in starts]
    curve: list[dict] = []
    done = [0, 0, 0]  # episodes, deliveries, steps

    def check(episode: int) -> dict:
        rolls = [greedy_rollout(check_env, robots, s) for s in starts]
        eff = [
            (opt / r.steps if r.delivered else 0.0) if opt else float(r.delivered)
            for r, opt in zip(rolls, optima, strict=True)
        ]
        return {
            "episode": episode,
            "delivered": sum(r.delivered for r in rolls),
            "steps": [r.steps for r in rolls],
            "all": all(r.delivered for r in rolls),
            "efficiency": statistics.mean(eff),
        }

    def on_episode(summary) -> None:
        done[0] += 1
        done[1] += bool(summary.delivered)
        done[2] += summary.steps
        if every and (done[0] % every == 0 or done[0] == episodes):
            curve.append(check(done[0]))

    cpu0 = time.process_time()
    run_episodes(
        replicas,
        robots,
        episodes,
        on_episode,
        drain_every=spec.checkpoint_every,
        shaping=spec.shaping(),
    )
    train_cpu = time.process_time() - cpu0
    row: dict = {
        "check": FIRST,
        "training_deliveries": done[1],
        "training_steps": done[2],
        "train_cpu_seconds": round(train_cpu, 3),
        "states": max(r.learner.n_states for r in robots),
    }
    if first is not None:
        final = curve[-1]
        first_all = next((c["episode"] for c in curve if c["all"]), None)
        stable = None
        for c in reversed(curve):
            if not c["all"]:
                break
            stable = c["episode"]
        ratios = [s / o for s, o in zip(final["steps"], optima, strict=True) if o]
        row.update(
            {
                "starts": first["starts"],
                "check_starts": len(starts),
                "first_delivery": first_all,
                "stable_from": stable,
                "final_delivered": final["delivered"],
                "final_all": final["all"],
                "final_steps": statistics.mean(final["steps"]),
                "optimum": statistics.mean(optima) if all(optima) else None,
                "final_ratio": round(statistics.mean(ratios), 4) if ratios else None,
                "final_efficiency": round(final["efficiency"], 4),
                "held_last_3": len(curve) >= 3 and all(c["all"] for c in curve[-3:]),
            }
        )
    return robots, row, [{k: c[k] for k in ("episode", "delivered", "efficiency")} for c in curve]


# -- the second phase --------------------------------------------------------------------------
def second_phase(spec, trained, second: dict) -> list[dict]:
    """Every (set, method, policy) of ``second`` played by the trained tables."""
    from agents.choice import evaluation_policy, parse_choice
    from agents.policy import Greedy
    from agents.robot import Robot
    from approximator.data import from_snapshots, informed
    from approximator.models import build_model
    from deploy.eval_report import method_result
    from deploy.evaluation import evaluation_plan, evaluation_worlds, model_ask
    from deploy.local import play
    from world.evaluation import EvaluationLoop

    env = spec.world.build(spec.world_seed())
    space = env.observation_space
    data = None
    models: dict = {}
    fit_seconds: dict = {}
    optima: dict = {}
    rows = []
    for m in second["methods"]:
        model = None
        if m["model"] is not None:
            key = json.dumps([m["model"], m["options"], m["informed"]], sort_keys=True)
            if key not in models:
                if data is None:
                    data = from_snapshots({r.agent_id: r.snapshot() for r in trained}, space)
                if m["model"] == "mlp":
                    _one_thread()
                t0 = time.process_time()
                model = build_model(m["model"], m["options"])
                model.fit(informed(data) if m["informed"] else data, space)
                models[key] = model
                fit_seconds[key] = round(time.process_time() - t0, 3)
            model = models[key]
        for set_name in second["sets"]:
            plan = evaluation_plan(
                spec, env, set_name, (m["name"],), ask=m["ask"], escape=m["escape"]
            )
            for policy in second["policies"]:
                choice = parse_choice(policy, second["epsilon"])
                robots = [Robot(r.agent_id, r.learner, space, ask=plan.ask) for r in trained]
                team = [
                    evaluation_policy(
                        Greedy(
                            r,
                            escape=plan.escape,
                            asks={m["name"]: model_ask(model, c)} if model else {},
                        ),
                        choice,
                        spec.run.seed,
                    )
                    for c, r in enumerate(robots)
                ]
                worlds = evaluation_worlds(spec, plan)
                if choice.name == "greedy" and not plan.escape:  # deterministic: cut loops
                    worlds = [cut_loops(w) for w in worlds]
                loop = EvaluationLoop(worlds, plan.starts, plan.methods)
                t0 = time.process_time()
                play(loop, robots, team)
                res = method_result(
                    m["name"],
                    loop.episodes(m["name"]),
                    loop.n_agents,
                    env,
                    plan.starts,
                    answered=loop.answered[m["name"]],
                    failures=dict(loop.failures[m["name"]]),
                    optima=optima,
                ).to_dict()
                within = sum(1 for x in _ratios(res, plan.starts, optima) if x <= 2.0)
                first = plan.starts[0]
                if first not in optima:
                    optima[first] = env.optimal_steps(first)
                has_optimum = optima[first] is not None
                rows.append(
                    {
                        "check": SECOND,
                        "set": set_name,
                        "method": m["name"],
                        "policy": choice.label,
                        "starts": res["starts"],
                        "delivered": res["delivered"],
                        "delivered_rate": res["success_rate"],
                        "within_2x": within if has_optimum else None,
                        "within_2x_rate": res["within_2x"] if has_optimum else None,
                        "mean_steps": res["mean_steps"],
                        "mean_ratio": res["mean_ratio"],
                        "approximator_share": res["approximator_share"],
                        "fallback_failures": sum(res["fallback_failures"].values()),
                        "fit_cpu_seconds": fit_seconds.get(key) if model else None,
                        "eval_cpu_seconds": round(time.process_time() - t0, 3),
                    }
                )
    return rows


def _one_thread() -> None:
    """torch on one thread: a study's parallelism is its runs (``--jobs``), and a fit then
    computes alike on every machine and engine."""
    import torch

    torch.set_num_threads(1)


def _ratios(res: dict, starts, optima: dict) -> list[float]:
    out = []
    for s, ok, steps in zip(starts, res["delivered_by_start"], res["steps_by_start"], strict=True):
        if ok and optima.get(s):
            out.append(steps / optima[s])
    return out
