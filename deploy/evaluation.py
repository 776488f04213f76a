"""``wolfpack eval``: the paper's test of the second phase (section 4.1, Figures 6-7).

The Q-tables of a finished run act greedily (eq. 26) from a set of start cells; where a
robot's table does not know the state (``Robot.knows``) its fallback answers: nothing
(``qtable``: the table's own answer, action 0 for unvisited states), or a fitted ``kernel``
or ``mlp`` model, either in this process or over the bus (``approximator/act``, with a
timeout, falling back to the table's answer and counting the event).

``escape=True`` adds a loop escape to the greedy policy, for every method alike: a robot
that finds the joint observation it has already seen k times in this episode takes its
greedy action shifted by k (mod the number of actions) instead, so a deterministic policy
cannot repeat a dead end or a cycle forever.  It is not the paper's policy (eq. 26) and is
reported separately.

Start sets (:mod:`deploy.starts`) are the world's own (``World.evaluation_starts``): on the
grid ``bottom-row`` is every ordered choice of distinct bottom-row cells, one per agent (56
pairs for two agents on the paper's grid; the paper tests "from a random initial position on
the bottom line"), and ``random-free``, a harder set; the arena has ``tests`` (Table 2) and
``random``.  The figures and their report are :mod:`deploy.eval_report`'s: paths are compared
with the exact optimum where the world has one (``World.optimal_steps``, the grid's solver);
the arena's are kept as the rollouts' frames (where its robots went) and drawn from those.

Two evaluators: :func:`run_evaluation` plays the evaluation phase's lanes in this process
(what the agent processes do when the world drives it), the models found saved by the
service, fitted here, or asked over the bus; :func:`evaluate` plays one greedy rollout at a
time with each robot's ``Robot.fallback`` (the studies in ``bench/`` use it).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence

import numpy as np

from agents.evaluate import greedy_rollout
from agents.robot import Robot
from deploy.eval_report import MethodResult, loop_results, method_result, write_evaluation
from deploy.starts import start_set
from learner.registry import load_learner
from world.base import World
from world.evaluation import EvalEpisode

METHODS = ("qtable", "kernel", "mlp")


class ModelFallback:
    """``Robot.fallback`` answered by a fitted model in this process (one query per state,
    shared by the agents of a team through a small cache)."""

    def __init__(self, model, agent_col: int, cache: dict) -> None:
        self.model, self.col, self.cache = model, agent_col, cache
        self.answered = 0
        self.failures: dict[str, int] = {}

    def __call__(self, observation: Sequence[int]) -> int:
        key = tuple(observation)
        acts = self.cache.get(key)
        if acts is None:
            acts = self.cache[key] = self.model.act(np.array([key]))[0][0]
        self.answered += 1
        return int(acts[self.col])


def robots_from_snapshots(snapshots: dict[int, bytes], env: World, ask: str) -> list[Robot]:
    return [
        Robot(i, load_learner(snapshots[i]), env.observation_space, ask=ask)
        for i in sorted(snapshots)
    ]


def evaluate(
    env: World,
    snapshots: dict[int, bytes],
    method: str,
    starts: Sequence[tuple[tuple[int, int], ...]],
    *,
    fallback_factory: Callable[[int, int], Callable] | None = None,
    ask: str = "unvisited",
    optima: dict | None = None,
    escape: bool = False,
) -> MethodResult:
    """Greedy rollouts of the run's robots from every start; ``fallback_factory(agent_id,
    column)`` gives each robot's fallback (None: the Q-table alone)."""
    robots = robots_from_snapshots(snapshots, env, ask)
    if fallback_factory is not None:
        for col, r in enumerate(robots):
            r.fallback = fallback_factory(r.agent_id, col)
    frames = env.kind != "grid"  # the arena's paths are where its robots went
    episodes = []
    for i, s in enumerate(starts):
        roll = greedy_rollout(env, robots, s, frames=frames, escape=escape)
        episodes.append(EvalEpisode(i, roll.steps, roll.delivered, roll.outcome,
                                    roll.observations, roll.frames))  # fmt: skip
    answered, failures = 0, Counter()
    for r in robots:
        if r.fallback is not None:
            answered += r.fallback.answered
            failures.update(r.fallback.failures)
    return method_result(method, episodes, len(robots), env, starts, answered=answered,
                         failures=dict(failures), optima=optima)  # fmt: skip


def model_ask(model, col: int):
    """``agents.policy.Greedy``'s ask answered by a fitted model in this process: one batch,
    the same array and call as the service's for the states it has not answered before (it
    answers the others from its cache, computed in another batch: a state's actions do not
    depend on the batch, ``tests/test_approximator.py`` holds it)."""

    def ask(observations):
        acts, _ = model.act(np.array([list(o) for o in observations], dtype=np.int64))
        return [int(a) for a in acts[:, col]]

    return ask


def play_lanes(
    envs: Sequence[World],
    robots: Sequence[Robot],
    plan,
    asks: dict[str, Callable[[int, int], Callable]],
    *,
    choice=None,
    seed: int = 0,
):
    """The evaluation phase in this process: ``plan``'s passes over ``envs`` (its lanes), each
    robot deciding as an agent process does (``agents.policy.Greedy``, driven by
    ``deploy.local.play``); ``asks[method](agent_id, column)`` is a robot's ask for a
    method's pass (a method without one: the tables alone); ``choice``: the evaluation
    policy (``agents.choice``, None: greedy), its draws seeded by the run's ``seed``.  Returns
    the finished ``world.evaluation.EvaluationLoop``."""
    from agents.choice import evaluation_policy
    from agents.policy import Greedy
    from deploy.local import play
    from world.evaluation import EvaluationLoop

    loop = EvaluationLoop(envs, plan.starts, plan.methods, frames=envs[0].kind != "grid")
    team = [
        evaluation_policy(
            Greedy(r, escape=plan.escape,
                   asks={m: f(r.agent_id, c) for m, f in asks.items() if f is not None}),
            choice, seed)
        for c, r in enumerate(robots)
    ]  # fmt: skip
    play(loop, robots, team)
    return loop


DEFAULT_LANES = 128
"""Starts played at once in an evaluation (at most; never more than the set has)."""


def evaluation_plan(
    spec,
    env: World,
    starts: str,
    methods: Sequence[str],
    *,
    count: int = 100,
    ask: str | None = None,
    escape: bool = False,
    lanes: int | None = None,
    timeout: float | None = None,
    policy: str = "greedy",
):
    """The ``world.evaluation.EvaluationPlan`` of a run: the world's start set ``starts``
    (ValueError naming the sets it has), the spec's ask and timeout unless given;
    ``policy``: the evaluation policy by name (``agents.choice.parse_choice``), its draws
    seeded by the run seed."""
    from agents.choice import parse_choice
    from world.evaluation import EvaluationPlan

    choice = parse_choice(policy)

    chosen = tuple(start_set(env, starts, count=count, seed=spec.run.seed))
    if not chosen:
        raise ValueError(f"the start set {starts!r} of this world is empty")
    n = min(len(chosen), DEFAULT_LANES) if lanes is None else lanes
    if not 1 <= n <= len(chosen):
        raise ValueError(f"lanes must be 1..{len(chosen)} (the starts of {starts!r}), not {n}")
    return EvaluationPlan(
        starts,
        chosen,
        tuple(methods),
        n,
        ask=ask or spec.approximator.ask,
        escape=escape,
        timeout=spec.approximator.timeout if timeout is None else timeout,
        world=tuple(sorted(env.evaluation_overrides(starts).items())),
        policy=choice.name,
        epsilon=choice.epsilon,
        seed=spec.run.seed,
    )


def plan_choice(plan):
    """The evaluation policy (``agents.choice.Choice``) a plan's robots play."""
    from agents.choice import Choice

    return Choice(plan.policy, plan.epsilon)


def evaluation_worlds(spec, plan) -> list[World]:
    """One world per lane of ``plan``: the run's, with the plan's evaluation-only settings
    (``plan.world``, e.g. sensor noise for the arena's ``*-noisy`` sets)."""
    from dataclasses import replace

    config = replace(spec.world, **dict(plan.world)) if plan.world else spec.world
    return [config.build(spec.world_seed()) for _ in range(plan.lanes)]


def run_evaluation(
    spec,
    run_dir,
    *,
    methods: Sequence[str],
    starts: str = "bottom-row",
    count: int = 100,
    ask: str | None = None,
    client=None,
    timeout: float | None = None,
    png=None,
    log=print,
    escape: bool = False,
    lanes: int | None = None,
    policy: str = "greedy",
) -> dict:
    """Evaluate a finished run (``run_dir`` holds its snapshots) with every method, the
    robots in this process playing the evaluation phase's lanes (:func:`play_lanes`, what
    the agent processes do when the world drives it).  Models come from the service over
    the bus when ``client`` is given, else from the models the service saved in
    ``runs/<run>/approximator/models/``, else they are fitted here with the default options.
    ``policy``: the evaluation policy by name (``agents.choice``: greedy, sample,
    epsilon-greedy[:EPSILON])."""
    env = spec.world.build(spec.world_seed())
    snaps = {i: run_dir.read_snapshot(i) for i in range(spec.world.agents)}
    plan = evaluation_plan(
        spec,
        env,
        starts,
        methods,
        count=count,
        ask=ask,
        escape=escape,
        lanes=lanes,
        timeout=timeout,
        policy=policy,
    )
    choice = plan_choice(plan)
    asks, models = method_asks(methods, run_dir, snaps, env, plan, client, log)
    robots = robots_from_snapshots(snaps, env, plan.ask)
    envs = evaluation_worlds(spec, plan)
    loop = play_lanes(envs, robots, plan, asks, choice=choice, seed=plan.seed)
    results = loop_results(loop, env, plan.starts)
    where = "robots in this process" + (", approximator over the bus" if client else "")
    return write_evaluation(
        spec,
        run_dir,
        env,
        plan,
        results,
        where=where,
        via_bus=client is not None,
        png=png,
        extra={"models": models} if models else None,
        policy=choice.label,
    )


def method_asks(methods, run_dir, snaps, env, plan, client, say) -> tuple[dict, dict]:
    """Each approximator method's ask for :func:`play_lanes`: over the bus with ``client``
    (``approximator/act``, the plan's timeout), else the service's saved model of the run, or
    one fitted here on ``snaps`` with the default options; and the model version used
    (None: fitted here).  ``say`` reports which."""
    from approximator.client import bus_ask
    from approximator.data import from_snapshots
    from approximator.models import build_model
    from approximator.store import ModelStore

    saved = ModelStore(run_dir.path / "approximator").load_models() if client is None else {}
    data = None
    asks: dict = {}
    models: dict = {}
    for method in methods:
        if method == "qtable":
            continue
        if client is not None:
            asks[method] = lambda agent_id, col, m=method: bus_ask(
                client, agent_id, m, timeout=plan.timeout
            )
            continue
        if method in saved:
            model, record = saved[method]
            say(f"  {method}: the service's model version {record['version']}")
            models[method] = record["version"]
        else:
            if data is None:
                data = from_snapshots(snaps, env.observation_space)
            model = build_model(method)
            model.fit(data, env.observation_space)
            say(f"  {method}: no saved model; fitted here with the default options")
            models[method] = None
        asks[method] = lambda agent_id, col, model=model: model_ask(model, col)
    return asks, models
