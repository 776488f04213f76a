"""An evaluation's figures: per method, what a pass delivered (:class:`MethodResult`), the
table ``wolfpack eval`` and ``wolfpack up --evaluate`` print, ``eval-<starts>.json`` with the
PNG of the paths, and why an evaluation's figures are not what was asked for."""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field

from world.base import World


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
    has_optimum: bool | None = None  # the world knows the optimum (the grid), once asked

    def add(
        self, env: World, start, steps: int, delivered: bool, path, n_agents: int, optima: dict
    ) -> None:
        """One episode from ``start`` (``path``: its observations, or the arena's frames),
        its ratio to the exact optimum where the world has one (``optima``: a cache)."""
        self.agent_steps += steps * n_agents
        self.paths.append(path)
        self.outcomes.append(delivered)
        self.episode_steps.append(steps)
        if self.has_optimum is None or delivered:
            if start not in optima:
                optima[start] = env.optimal_steps(start)
            if self.has_optimum is None:
                self.has_optimum = optima[start] is not None
        if delivered:
            self.delivered += 1
            self.steps.append(steps)
            if optima[start]:
                self.ratios.append(steps / optima[start])

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "starts": self.starts,
            "delivered": self.delivered,
            "success_rate": round(self.delivered / self.starts, 4) if self.starts else None,
            "mean_steps": round(statistics.mean(self.steps), 2) if self.steps else None,
            "mean_ratio": round(statistics.mean(self.ratios), 4) if self.ratios else None,
            "within_2x": round(sum(1 for x in self.ratios if x <= 2.0) / self.starts, 4)
            if self.starts and self.has_optimum is not False
            else None,  # no optimum to compare with (the arena's): not 0 %
            "approximator_share": round(self.answered / self.agent_steps, 4)
            if self.agent_steps
            else 0.0,
            "fallback_failures": dict(self.failures),
            "steps_by_start": list(self.episode_steps),
            "delivered_by_start": list(self.outcomes),
        }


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
        path = ep.frames if frames else ep.path
        res.add(env, starts[ep.start], ep.steps, ep.delivered, path, n_agents, optima)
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


def evaluation_failure(ev: dict) -> str | None:
    """Why an evaluation's figures are not what was asked for (it stopped early, or the
    approximator fitted no models, so its rows are the tables' own), or None."""
    unfit = [f for f in ev.get("fits", []) if "error" in f]
    if unfit:
        played = [m["method"] for m in ev.get("methods", []) if m.get("method") != "qtable"]
        return f"the approximator fitted no models ({unfit[0]['error']}); " + (
            "the kernel and MLP rows are the Q-tables' own"  # an evaluation of an older build
            if played
            else "no pass was played without them"
        )
    if ev.get("error"):
        return f"it stopped early: {ev['error']}"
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
        within = f"{100 * d['within_2x']:15.1f} %" if d["within_2x"] is not None else f"{'-':>17s}"
        fails = sum(d["fallback_failures"].values())
        extra = f" ({fails} fallbacks to the table)" if fails else ""
        lines.append(
            f"  {d['method']:7s}  {d['delivered']:3d}/{d['starts']:<3d} "
            f"({100 * d['success_rate']:5.1f} %)"
            f"  {within}  {steps:>10s}  {ratio:>10s}  "
            f"{100 * d['approximator_share']:5.1f} %{extra}"
        )
    return "\n".join(lines)


def evaluation_title(run: str, plan, *, where: str, policy: str = "greedy") -> str:
    how = "greedy Q-tables" if policy == "greedy" else f"policy {policy} of the tables"
    return (
        f"evaluation of {run} from {len(plan.starts)} {plan.starts_name} starts "
        f"({how}{', loop escape' if plan.escape else ''}, approximator where a table "
        f"does not know the state: {plan.ask}; {where})"
    )


def evaluation_name(starts: str, policy: str = "greedy") -> str:
    """``eval-<starts>`` (greedy) or ``eval-<starts>-<policy>``: the evaluation's file stem."""
    return f"eval-{starts}" if policy == "greedy" else f"eval-{starts}-{policy.replace(':', '-')}"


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
    policy: str = "greedy",
) -> dict:
    """``eval-<starts>.json`` (``eval-<starts>-<policy>.json`` for a policy other than
    greedy; and a PNG of the paths, if the viewer extra is installed) in the run directory;
    returns the report, with its table."""
    report = {
        "run": spec.run.name,
        "starts": plan.starts_name,
        "n_starts": len(plan.starts),
        "ask": plan.ask,
        "via_bus": via_bus,
        "robots": where,
        "lanes": plan.lanes,
        "escape": plan.escape,
        "policy": policy,
        "methods": [r.to_dict() for r in results],
        **({"world": dict(plan.world)} if getattr(plan, "world", ()) else {}),
        **(extra or {}),
    }
    stem = evaluation_name(plan.starts_name, policy)
    run_dir.write_json(f"{stem}.json", report)
    if png is not False and results:  # an evaluation stopped before its first pass: no paths
        try:
            from viewer.plots import arena_paths, evaluation_paths

            out = png or run_dir.path / f"{stem}.png"
            title = f"{spec.run.name}: {plan.starts_name} starts"
            if env.kind == "grid":
                evaluation_paths(env.layout, results, out, title=title)
            else:
                arena_paths(env.scene(), results, out, title=title)
            report["png"] = str(out)
        except ImportError:
            pass
    title = evaluation_title(spec.run.name, plan, where=where, policy=policy)
    report["table"] = format_table(results, title)
    return report
