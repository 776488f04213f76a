"""In-process training: the world and every robot in one Python process.

The same schedules (:class:`world.episodes.Lockstep`, :class:`world.evaluation.EvaluationLoop`),
:class:`agents.robot.Robot` objects and policies (:mod:`agents.policy`) that the distributed
runtime uses, with function calls in place of the bus (:func:`play`), so a local run and a
distributed run of one spec and seed leave byte-identical snapshots.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from agents.evaluate import greedy_rollout
from agents.policy import Learning, lane_states
from agents.robot import Robot
from deploy.progress import TrainingProgress
from deploy.report import convergence, greedy_check
from deploy.spec import RunSpec
from learner.registry import build_learner
from storage.rundir import RunDir
from world.base import World
from world.episodes import EpisodeSummary, Lockstep
from world.lanes import Schedule
from world.spaces import MultiDiscrete

log = logging.getLogger("wolfpack.train")


@dataclass
class LocalRun:
    report: dict
    robots: list[Robot]
    records: list[dict]  # one per episode, as in episodes.jsonl


def make_robot(spec: RunSpec, agent_id: int, n_actions: int, space: MultiDiscrete) -> Robot:
    """Robot ``agent_id`` of a run, its learner seeded from the run seed: the one place robots
    are built, in-process and in agent processes alike."""
    learner = build_learner(n_actions, spec.learner, seed=spec.agent_seed(agent_id))
    return Robot(agent_id, learner, space)


def make_robots(spec: RunSpec, n_actions: int, space: MultiDiscrete) -> list[Robot]:
    return [make_robot(spec, i, n_actions, space) for i in range(spec.world.agents)]


def play(
    schedule: Schedule,
    robots: Sequence[Robot],
    policies: Sequence,
    on_ended: Callable[[list], None] | None = None,
) -> None:
    """The lockstep with the robots called directly, for any schedule
    (:class:`world.lanes.Schedule`: training's ``world.episodes.Lockstep``, the
    evaluation's ``world.evaluation.EvaluationLoop``): what
    the world server and the agent processes do together over the bus, each robot answering
    every lane of a tick with its policy (``agents.policy``) and then doing what can wait.
    ``on_ended`` gets what ended at each tick (episode summaries, evaluation episodes)."""
    failures: Counter = Counter()
    while not schedule.finished:
        actions, answered = [], 0
        for robot, policy, v in zip(robots, policies, schedule.views(), strict=True):
            acts, n, failed = policy.decide(v, lane_states(robot, v))
            policy.after()
            actions.append(acts)
            answered += n
            if failed:
                failures.update(failed)
        ended = schedule.advance(actions, answered, failures)
        if failures:  # a fresh one for the next tick (an empty one serves every tick)
            failures = Counter()
        if ended and on_ended is not None:
            on_ended(ended)


def run_episodes(
    worlds: World | Sequence[World],
    robots: Sequence[Robot],
    episodes: int,
    on_episode: Callable[[EpisodeSummary], None] | None = None,
    *,
    drain_every: int = 0,
    shaping=None,
) -> None:
    """Train ``robots`` for ``episodes`` episodes in ``worlds`` (one, or the replicas of
    ``[world] replicas``: the lanes), calling ``on_episode`` with each finished episode;
    ``shaping``: the spec's reward shaping (``RunSpec.shaping()``), None for none."""

    def ended(summaries: list) -> None:
        if on_episode is not None:
            for summary in summaries:
                on_episode(summary)

    loop = Lockstep(worlds, episodes, drain_every=drain_every, shaping=shaping)
    play(loop, robots, [Learning(r) for r in robots], ended)


def train_local(
    spec: RunSpec, run_dir: RunDir | None = None, *, progress: bool = False
) -> LocalRun:
    """Train ``spec`` in this process; write the run directory if one is given."""
    replicas = spec.world.build_replicas(spec.world_seed())
    env = replicas[0]
    eval_env = spec.world.build(spec.world_seed())
    robots = make_robots(spec, env.n_actions, env.observation_space)
    every_eval = spec.evaluation.every
    every_snap = spec.checkpoint_every
    if run_dir is not None:
        run_dir.write_spec(spec.to_toml())
        log = run_dir.episodes_writer()
    bar = TrainingProgress(spec.run.episodes, spec.run.name) if progress else None
    records: list[dict] = []
    t0 = time.perf_counter()

    def on_episode(summary: EpisodeSummary) -> None:
        rec = summary.to_dict()
        done = len(records) + 1  # episodes finished (replicas finish them out of order)
        if every_eval and done % every_eval == 0:
            roll = greedy_rollout(eval_env, robots)
            rec["greedy_delivered"] = roll.delivered
            rec["greedy_steps"] = roll.steps if roll.delivered else None
        records.append(rec)
        if run_dir is not None:
            log.append(rec)
            if done % every_snap == 0:
                for r in robots:
                    run_dir.write_snapshot(r.agent_id, r.snapshot(), done)
        if bar is not None:
            bar.episode(summary.steps, summary.returns, summary.delivered)

    try:
        run_episodes(replicas, robots, spec.run.episodes, on_episode, drain_every=every_snap,
                     shaping=spec.shaping())  # fmt: skip
    finally:
        if bar is not None:
            bar.close()
        if run_dir is not None:
            log.close()
    seconds = time.perf_counter() - t0
    steps = sum(r["steps"] for r in records)
    report = build_report(spec, eval_env, robots, records, steps, seconds, mode="local")
    if run_dir is not None:
        for r in robots:  # numbered too: the run's last checkpoint, as agent processes keep
            run_dir.write_snapshot(r.agent_id, r.snapshot(), spec.run.episodes)
        run_dir.write_json("report.json", report)
        write_run_report(run_dir, eval_env)
    return LocalRun(report, robots, records)


def write_run_report(run_dir: RunDir, env=None) -> None:
    """``report.md`` with its PNG plots (learning curves, greedy path, evaluations) in the run
    directory, from what the run left there (:mod:`deploy.report`); ``env`` is the run's
    world (for drawing on its map)."""
    try:
        from deploy.report import write_report
    except ImportError:  # the viewer extra is not installed
        return
    write_report(run_dir, env)


def build_report(
    spec: RunSpec,
    env: World,
    robots: list[Robot],
    records: list[dict],
    steps: int,
    seconds: float,
    *,
    mode: str,
) -> dict:
    """``env`` is the run's world, used for the final greedy check (it gets reset)."""
    return {
        "run": spec.run.name,
        "mode": mode,
        "seed": spec.run.seed,
        "episodes": spec.run.episodes,
        "agents": spec.world.agents,
        "spec_digest": spec.digest(),
        "training": {
            "steps": steps,
            "seconds": round(seconds, 3),
            "steps_per_second": round(steps / seconds, 1) if seconds > 0 else None,
            "deliveries": sum(1 for r in records if r["delivered"]),
        },
        "convergence": convergence(records),
        "greedy": greedy_check(env, robots),
        "learners": [
            {"id": r.agent_id, "states": r.learner.n_states, "epsilon": r.learner.epsilon}
            for r in robots
        ],
    }
