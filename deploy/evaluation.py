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
from world.grid import FREE, GridState, Layout
from world.solver import optimal_steps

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


def format_table(results: Sequence[MethodResult], title: str) -> str:
    lines = [
        title,
        "  method   delivered        within 2x optimum  mean steps  mean ratio  "
        "steps answered by the approximator",
    ]
    for r in results:
        d = r.to_dict()
        steps = f"{d['mean_steps']:.1f}" if d["mean_steps"] is not None else "-"
        ratio = f"{d['mean_ratio']:.2f}" if d["mean_ratio"] is not None else "-"
        fails = sum(d["fallback_failures"].values())
        extra = f" ({fails} fallbacks to the table)" if fails else ""
        lines.append(
            f"  {r.method:7s}  {r.delivered:3d}/{r.starts:<3d} ({100 * d['success_rate']:5.1f} %)"
            f"  {100 * d['within_2x']:15.1f} %  {steps:>10s}  {ratio:>10s}  "
            f"{100 * d['approximator_share']:5.1f} %{extra}"
        )
    return "\n".join(lines)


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
) -> dict:
    """Evaluate a finished run (``run_dir`` holds its snapshots) with every method.  Models
    come from the service over the bus when ``client`` is given, else from the models the
    service saved in ``runs/<run>/approximator/models/``, else they are fitted here with
    the default options."""
    from approximator.client import BusFallback
    from approximator.data import from_snapshots
    from approximator.models import build_model
    from approximator.store import ModelStore

    env = spec.world.build(spec.world_seed())
    snaps = {i: run_dir.read_snapshot(i) for i in range(spec.world.agents)}
    ask = ask or spec.approximator.ask
    timeout = spec.approximator.timeout if timeout is None else timeout
    chosen = start_set(env, starts, count=count, seed=spec.run.seed)
    saved = ModelStore(run_dir.path / "approximator").load_models() if client is None else {}
    data = None
    optima: dict = {}
    results = []
    for method in methods:
        factory = None
        if method != "qtable" and client is not None:

            def factory(agent_id, col, method=method):
                return BusFallback(client, agent_id, method, timeout=timeout)

        elif method != "qtable":
            if method in saved:
                model, record = saved[method]
                log(f"  {method}: the service's model version {record['version']}")
            else:
                if data is None:
                    data = from_snapshots(snaps, env.observation_space)
                model = build_model(method)
                model.fit(data, env.observation_space)
                log(f"  {method}: no saved model; fitted here with the default options")
            cache: dict = {}

            def factory(agent_id, col, model=model, cache=cache):
                return ModelFallback(model, col, cache)

        res = evaluate(
            env, snaps, method, chosen, fallback_factory=factory, ask=ask, optima=optima,
            escape=escape,
        )  # fmt: skip
        results.append(res)
    title = (
        f"evaluation of {spec.run.name} from {len(chosen)} {starts} starts "
        f"(greedy Q-tables{', loop escape' if escape else ''}, approximator where a table "
        f"does not know the state: {ask})"
    )
    report = {
        "run": spec.run.name,
        "starts": starts,
        "n_starts": len(chosen),
        "ask": ask,
        "via_bus": client is not None,
        "escape": escape,
        "methods": [r.to_dict() for r in results],
    }
    run_dir.write_json(f"eval-{starts}.json", report)
    if png is not False:
        try:
            from viewer.plots import arena_paths, evaluation_paths

            out = png or run_dir.path / f"eval-{starts}.png"
            title = f"{spec.run.name}: {starts} starts"
            if env.kind == "grid":
                evaluation_paths(env.layout, results, out, title=title)
            else:
                arena_paths(env.scene(), results, out, title=title)
            report["png"] = str(out)
        except ImportError:
            pass
    report["table"] = format_table(results, title)
    return report
