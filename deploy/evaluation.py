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

Start sets are the world's own (``World.evaluation_starts``): on the grid ``bottom-row`` is
every ordered choice of distinct bottom-row cells, one per agent (56 pairs for two agents on
the paper's grid; the paper tests "from a random initial position on the bottom line"), and
here ``random-free`` adds a seeded sample of distinct free cells anywhere below the home row,
a harder set; the arena has ``tests`` (Table 2) and ``random``.  Paths are compared with the
exact optimum where the world has one (``World.optimal_steps``, the grid's solver); the
arena's are kept as the rollouts' frames (where its robots went) and drawn from those.
"""

from __future__ import annotations

import itertools
import random
import statistics
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from agents.evaluate import Rollout, greedy_rollout
from agents.robot import Robot
from learner.wolf_phc import WoLFPHC
from world.base import DELIVERED, World
from world.grid import optimal_steps
from world.grid_types import FREE, GridState, Layout

METHODS = ("qtable", "kernel", "mlp")


def bottom_row_starts(layout: Layout, n_agents: int) -> list[tuple[tuple[int, int], ...]]:
    cells = [
        (x, 1)
        for x in range(1, layout.width + 1)
        if (x, 1) not in layout.obstacles and (x, 1) != layout.target
    ]
    return list(itertools.permutations(cells, n_agents))


def random_free_starts(
    layout: Layout, n_agents: int, count: int = 100, seed: int = 0
) -> list[tuple[tuple[int, int], ...]]:
    cells = [
        (x, y)
        for y in range(1, layout.home_row)
        for x in range(1, layout.width + 1)
        if (x, y) not in layout.obstacles and (x, y) != layout.target
    ]
    rng = random.Random(seed)
    out: list[tuple[tuple[int, int], ...]] = []
    tries = 0
    while len(out) < count and tries < 50 * count:
        tries += 1
        s = tuple(rng.sample(cells, n_agents))
        if s not in out and optimal_steps(layout, n_agents, _start_state(layout, s)) is not None:
            out.append(s)
    return out


def start_sets(env: World) -> list[str]:
    names = list(env.evaluation_starts())
    return [*names, "random-free"] if env.kind == "grid" else names


def start_set(env: World, name: str, *, count: int = 100, seed: int = 0) -> list:
    """The named set of starts of ``env`` (ValueError naming the sets it has)."""
    sets = env.evaluation_starts()
    if name in sets:
        return list(sets[name])
    if name == "random-free" and env.kind == "grid":
        return random_free_starts(env.layout, env.n_agents, count, seed)
    raise ValueError(f"the {env.kind} world has no start set {name!r}; it has {start_sets(env)}")


def _start_state(layout: Layout, starts) -> GridState:
    return GridState(tuple(starts), (FREE,) * len(starts), layout.target)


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


@dataclass
class MethodResult:
    method: str
    starts: int
    delivered: int
    steps: list[int] = field(default_factory=list)  # of delivered episodes
    ratios: list[float] = field(default_factory=list)
    agent_steps: int = 0
    answered: int = 0
    failures: dict = field(default_factory=dict)
    paths: list[tuple[tuple[int, ...], ...]] = field(default_factory=list)
    outcomes: list[bool] = field(default_factory=list)
    episode_steps: list[int] = field(default_factory=list)  # per start, delivered or not

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "starts": self.starts,
            "delivered": self.delivered,
            "success_rate": round(self.delivered / self.starts, 4) if self.starts else None,
            "mean_steps": round(statistics.mean(self.steps), 2) if self.steps else None,
            "mean_ratio": round(statistics.mean(self.ratios), 4) if self.ratios else None,
            "within_2x": round(sum(1 for x in self.ratios if x <= 2.0) / self.starts, 4)
            if self.starts
            else None,
            "approximator_share": round(self.answered / self.agent_steps, 4)
            if self.agent_steps
            else 0.0,
            "fallback_failures": dict(self.failures),
            "steps_by_start": list(self.episode_steps),
            "delivered_by_start": list(self.outcomes),
        }


def escape_rollout(env: World, robots: Sequence[Robot], start, *, frames: bool = False) -> Rollout:
    """A greedy rollout with the loop escape of the module docstring (each robot counts the
    observations it has seen itself)."""
    path = [env.reset(start)]
    obs = env.observations()
    shown = [env.frame()] if frames else []
    seen = [Counter() for _ in robots]
    n = env.n_actions
    while True:
        acts = []
        for r, o, c in zip(robots, obs, seen, strict=True):
            c[o] += 1
            acts.append((r.greedy_action(o) + c[o] - 1) % n)
        res = env.step(acts)
        obs = res.observations
        path.append(res.observation)
        if frames:
            shown.append(env.frame())
        if res.terminated or res.truncated:
            outcome = env.outcome
            return Rollout(outcome == DELIVERED, env.steps, tuple(path), outcome, tuple(shown))


def robots_from_snapshots(snapshots: dict[int, bytes], env: World, ask: str) -> list[Robot]:
    return [
        Robot(i, WoLFPHC.from_snapshot(snapshots[i]), env.observation_space, ask=ask)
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
    res = MethodResult(method, len(starts), 0)
    optima = {} if optima is None else optima
    frames = env.kind != "grid"  # the arena's paths are where its robots went
    for s in starts:
        rollout = escape_rollout if escape else greedy_rollout
        roll = rollout(env, robots, s, frames=frames)
        res.agent_steps += roll.steps * len(robots)
        res.paths.append(roll.frames if frames else roll.observations)
        res.outcomes.append(roll.delivered)
        res.episode_steps.append(roll.steps)
        if roll.delivered:
            res.delivered += 1
            res.steps.append(roll.steps)
            if s not in optima:
                optima[s] = env.optimal_steps(s)
            if optima[s]:
                res.ratios.append(roll.steps / optima[s])
    for r in robots:
        fb = r.fallback
        if fb is not None:
            res.answered += fb.answered
            for k, v in fb.failures.items():
                res.failures[k] = res.failures.get(k, 0) + v
    return res


def method_result(
    method: str,
    episodes: Sequence,
    n_agents: int,
    env: World,
    starts: Sequence,
    *,
    answered: int = 0,
    failures: dict | None = None,
    optima: dict | None = None,
) -> MethodResult:
    """A method's result from its episodes (``world.evaluation.EvalEpisode``, in the order of
    ``starts``): what :func:`evaluate` reports, for the lanes of the evaluation phase."""
    res = MethodResult(method, len(episodes), 0, answered=answered, failures=dict(failures or {}))
    optima = {} if optima is None else optima
    frames = env.kind != "grid"  # the arena's paths are where its robots went
    for ep in episodes:
        s = starts[ep.start]
        res.agent_steps += ep.steps * n_agents
        res.paths.append(ep.frames if frames else ep.path)
        res.outcomes.append(ep.delivered)
        res.episode_steps.append(ep.steps)
        if ep.delivered:
            res.delivered += 1
            res.steps.append(ep.steps)
            if s not in optima:
                optima[s] = env.optimal_steps(s)
            if optima[s]:
                res.ratios.append(ep.steps / optima[s])
    return res


def loop_results(loop, env: World, starts: Sequence) -> list[MethodResult]:
    """Every finished pass of an ``EvaluationLoop`` as a :class:`MethodResult`."""
    optima: dict = {}
    return [
        method_result(
            m,
            loop.episodes(m),
            loop.n_agents,
            env,
            starts,
            answered=loop.answered[m],
            failures=dict(loop.failures[m]),
            optima=optima,
        )
        for m in loop.methods
        if m in loop.results and all(e is not None for e in loop.results[m])
    ]


def model_ask(model, col: int):
    """``GreedyLanes``' ask answered by a fitted model in this process: one batch, exactly as
    the service answers an ``approximator/act`` query (the same array, the same call)."""

    def ask(observations):
        acts, _ = model.act(np.array([list(o) for o in observations], dtype=np.int64))
        return [int(a) for a in acts[:, col]]

    return ask


def play_lanes(
    envs: Sequence[World],
    robots: Sequence[Robot],
    plan,
    asks: dict[str, Callable[[int, int], Callable]],
):
    """The evaluation phase in this process: ``plan``'s passes over ``envs`` (its lanes), each
    robot deciding as an agent process does (``agents.evaluate.GreedyLanes``);
    ``asks[method](agent_id, column)`` is a robot's ask for a method's pass (a method
    without one: the tables alone).  Returns the finished ``world.evaluation.EvaluationLoop``."""
    from agents.evaluate import GreedyLanes
    from world.evaluation import EvaluationLoop

    loop = EvaluationLoop(envs, plan.starts, plan.methods, frames=envs[0].kind != "grid")
    team = [GreedyLanes(r, envs[0].n_actions, escape=plan.escape) for r in robots]
    while not loop.finished:
        loop.begin_pass()
        factory = asks.get(loop.method)
        ask = [None if factory is None else factory(r.agent_id, c) for c, r in enumerate(robots)]
        while loop.in_pass:
            views = loop.views()
            nil = loop.expected_nil()
            actions, answered, failures = [], 0, Counter()
            for member, v, a in zip(team, views, ask, strict=True):
                acts, n, f = member.decide(v.step, v.observation, nil, a)
                actions.append(acts)
                answered += n
                failures.update(f)
            loop.advance(actions, answered, failures)
    return loop


def evaluation_failure(ev: dict) -> str | None:
    """Why an evaluation's figures are not what was asked for (it stopped early, or the
    approximator fitted no models, so its rows are the tables' own), or None."""
    if ev.get("error"):
        return f"it stopped early: {ev['error']}"
    unfit = [f for f in ev.get("fits", []) if "error" in f]
    if unfit:
        return (
            f"the approximator fitted no models ({unfit[0]['error']}); the kernel and MLP rows "
            "are the Q-tables' own"
        )
    return None


def format_table(results: Sequence, title: str) -> str:
    """The evaluation table; ``results``: :class:`MethodResult` objects or their
    ``to_dict()`` (as ``eval-<starts>.json`` holds them)."""
    lines = [
        title,
        "  method   delivered        within 2x optimum  mean steps  mean ratio  "
        "steps answered by the approximator",
    ]
    for r in results:
        d = r if isinstance(r, dict) else r.to_dict()
        steps = f"{d['mean_steps']:.1f}" if d["mean_steps"] is not None else "-"
        ratio = f"{d['mean_ratio']:.2f}" if d["mean_ratio"] is not None else "-"
        fails = sum(d["fallback_failures"].values())
        extra = f" ({fails} fallbacks to the table)" if fails else ""
        lines.append(
            f"  {d['method']:7s}  {d['delivered']:3d}/{d['starts']:<3d} "
            f"({100 * d['success_rate']:5.1f} %)"
            f"  {100 * d['within_2x']:15.1f} %  {steps:>10s}  {ratio:>10s}  "
            f"{100 * d['approximator_share']:5.1f} %{extra}"
        )
    return "\n".join(lines)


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
):
    """The ``world.evaluation.EvaluationPlan`` of a run: the world's start set ``starts``
    (ValueError naming the sets it has), the spec's ask and timeout unless given."""
    from world.evaluation import EvaluationPlan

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
    )


def evaluation_title(run: str, plan, *, where: str) -> str:
    return (
        f"evaluation of {run} from {len(plan.starts)} {plan.starts_name} starts "
        f"(greedy Q-tables{', loop escape' if plan.escape else ''}, approximator where a table "
        f"does not know the state: {plan.ask}; {where})"
    )


def write_evaluation(
    spec,
    run_dir,
    env: World,
    plan,
    results: Sequence[MethodResult],
    *,
    where: str,
    via_bus: bool,
    png=None,
    extra: dict | None = None,
) -> dict:
    """``eval-<starts>.json`` (and a PNG of the paths, if the viewer extra is installed) in
    the run directory; returns the report, with its table."""
    report = {
        "run": spec.run.name,
        "starts": plan.starts_name,
        "n_starts": len(plan.starts),
        "ask": plan.ask,
        "via_bus": via_bus,
        "robots": where,
        "lanes": plan.lanes,
        "escape": plan.escape,
        "methods": [r.to_dict() for r in results],
        **(extra or {}),
    }
    run_dir.write_json(f"eval-{plan.starts_name}.json", report)
    if png is not False and results:  # an evaluation stopped before its first pass: no paths
        try:
            from viewer.plots import arena_paths, evaluation_paths

            out = png or run_dir.path / f"eval-{plan.starts_name}.png"
            title = f"{spec.run.name}: {plan.starts_name} starts"
            if env.kind == "grid":
                evaluation_paths(env.layout, results, out, title=title)
            else:
                arena_paths(env.scene(), results, out, title=title)
            report["png"] = str(out)
        except ImportError:
            pass
    report["table"] = format_table(results, evaluation_title(spec.run.name, plan, where=where))
    return report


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
) -> dict:
    """Evaluate a finished run (``run_dir`` holds its snapshots) with every method, the
    robots in this process playing the evaluation phase's lanes (:func:`play_lanes`, what
    the agent processes do when the world drives it).  Models come from the service over
    the bus when ``client`` is given, else from the models the service saved in
    ``runs/<run>/approximator/models/``, else they are fitted here with the default options."""
    from approximator.client import bus_ask
    from approximator.data import from_snapshots
    from approximator.models import build_model
    from approximator.store import ModelStore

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
    )
    saved = ModelStore(run_dir.path / "approximator").load_models() if client is None else {}
    data = None
    asks: dict = {}
    models = {}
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
            log(f"  {method}: the service's model version {record['version']}")
            models[method] = record["version"]
        else:
            if data is None:
                data = from_snapshots(snaps, env.observation_space)
            model = build_model(method)
            model.fit(data, env.observation_space)
            log(f"  {method}: no saved model; fitted here with the default options")
            models[method] = None
        asks[method] = lambda agent_id, col, model=model: model_ask(model, col)
    robots = robots_from_snapshots(snaps, env, plan.ask)
    envs = [spec.world.build(spec.world_seed()) for _ in range(plan.lanes)]
    loop = play_lanes(envs, robots, plan, asks)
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
    )
