"""A study's outputs, from its runs' results alone (so they can be rewritten at any time)::

    OUT/results.csv       the tidy table: a row per run and check (first phase; second phase
                          per set, method and policy), the run's identity in front
    OUT/results.json      the same rows, with the study, its cells and how it ran
    OUT/curves.csv        every greedy check of the first phase (cell, seed, episode, ...)
    OUT/aggregates.csv    per cell and metric: IQM, median, mean with 95 % intervals
    OUT/improvement.csv   P(X > Y) with its interval, for the baseline and the chosen pairs
    OUT/study.md          the tables and the plots below
    OUT/aggregates.png    IQM per cell with 95 % intervals, one panel a metric
    OUT/profiles.png      performance profiles (the fraction of runs above each score)
    OUT/curves.png        sample efficiency: the IQM of the greedy check's score by episode
    OUT/improvement.png   probability of improvement, with intervals

Missing values are censored, not dropped: a run that never delivers (greedily, from every
check start) counts as the budget + 1 episodes for ``first_delivery`` and ``stable_from``.
"""

from __future__ import annotations

import contextlib
import csv
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study import stats
from study.design import Study
from study.engine import iter_rows
from study.run import FIRST, SECOND


@dataclass(frozen=True)
class Metric:
    name: str
    title: str
    higher: bool  # higher is better
    check: str
    censor: bool = False  # None -> budget + 1 (episodes never reached)
    percent: bool = False


METRICS = (
    Metric("first_delivery", "episodes to the first greedy delivery", False, FIRST, censor=True),
    Metric("stable_from", "greedy delivers at every later check from", False, FIRST, censor=True),
    Metric("final_ratio", "final greedy path / optimum", False, FIRST),
    Metric(
        "final_efficiency",
        "final greedy efficiency (optimum / steps, 0 if not delivered)",
        True,
        FIRST,
    ),
    Metric(
        "final_delivered_rate", "final greedy check: starts delivered", True, FIRST, percent=True
    ),
    Metric("delivered_rate", "delivered", True, SECOND, percent=True),
    Metric("within_2x_rate", "delivered within 2x the optimum", True, SECOND, percent=True),
)
BY_NAME = {m.name: m for m in METRICS}


def _value(row: dict, m: Metric, budget: int) -> float | None:
    if m.name == "final_delivered_rate":
        return row["final_delivered"] / row["check_starts"] if "final_delivered" in row else None
    v = row.get(m.name)
    if v is None and m.censor and m.name in row:
        return float(budget + 1)
    return None if v is None else float(v)


def group_key(row: dict) -> tuple:
    """(check, set, method, policy): what one aggregate is over."""
    return (row["check"], row.get("set", ""), row.get("method", ""), row.get("policy", ""))


def scores(study: Study, rows: list[dict]) -> dict:
    """{(cell, group key, metric): array of runs' values (in seed order)}."""
    out: dict = defaultdict(list)
    for row in rows:
        for m in METRICS:
            if m.check != row["check"]:
                continue
            v = _value(row, m, study.episodes)
            if v is not None:
                out[(row["cell"], group_key(row), m.name)].append(v)
    return {k: np.array(v) for k, v in out.items()}


def aggregates(study: Study, rows: list[dict]) -> list[dict]:
    """A row per (cell, check, set, method, policy, metric) with its estimates."""
    out = []
    censored = defaultdict(int)
    for row in rows:
        for m in METRICS:
            if m.censor and m.check == row["check"] and m.name in row and row[m.name] is None:
                censored[(row["cell"], group_key(row), m.name)] += 1
    for (cell, g, name), x in scores(study, rows).items():
        est = stats.aggregate(x)
        rec = {
            "cell": cell,
            "check": g[0],
            "set": g[1],
            "method": g[2],
            "policy": g[3],
            "metric": name,
            "runs": len(x),
            "censored": censored[(cell, g, name)],
        }
        for s, e in est.items():
            rec.update(
                {
                    s: e.to_dict()["value"],
                    f"{s}_lo": e.to_dict()["lo"],
                    f"{s}_hi": e.to_dict()["hi"],
                }
            )
        out.append(rec)
    return out


def improvements(study: Study, rows: list[dict]) -> list[dict]:
    """P(X > Y) (better, by each metric's direction) for the baseline against every other
    cell and for the chosen pairs, per group and metric."""
    pairs = []
    if study.baseline:
        b = study.cell(study.baseline)
        pairs += [(b, c) for c in study.cells if c.id != b.id]
    pairs += [(study.cell(x), study.cell(y)) for x, y in study.pairs]
    sc = scores(study, rows)
    groups = sorted({(g, n) for (_, g, n) in sc})
    out = []
    for x, y in pairs:
        for g, name in groups:
            a, b = sc.get((x.id, g, name)), sc.get((y.id, g, name))
            if a is None or b is None:
                continue
            sign = 1.0 if BY_NAME[name].higher else -1.0
            e = stats.probability_of_improvement(sign * a, sign * b)
            out.append(
                {
                    "x": x.id,
                    "x_label": x.label,
                    "y": y.id,
                    "y_label": y.label,
                    "check": g[0],
                    "set": g[1],
                    "method": g[2],
                    "policy": g[3],
                    "metric": name,
                    **{f"p_{k}": v for k, v in e.to_dict().items()},
                }
            )
    return out


# -- writing -----------------------------------------------------------------------------------
def write_outputs(study: Study, results: list[dict], out: Path, info: dict) -> dict:
    """Every file above; returns what study.md says first (for the command to print)."""
    rows = list(iter_rows(study, results))
    _csv(out / "results.csv", rows)
    curves = [{"cell": r["cell"], "seed": r["seed"], **c} for r in results for c in r["curve"]]
    _csv(out / "curves.csv", curves)
    agg = aggregates(study, rows)
    _csv(out / "aggregates.csv", agg)
    imp = improvements(study, rows)
    _csv(out / "improvement.csv", imp)
    costs = {
        "wall_seconds_of_runs": round(sum(r["wall_seconds"] for r in results), 1),
        "cpu_seconds_of_runs": round(sum(r["cpu_seconds"] for r in results), 1),
    }
    (out / "results.json").write_text(
        json.dumps(
            {
                "study": study.name,
                "file": str(study.path),
                "episodes": study.episodes,
                "seeds": list(study.seeds),
                "checks": study.checks(),
                "cells": [
                    {
                        "id": c.id,
                        "label": c.label,
                        "spec": c.spec_name,
                        "variant": c.variant,
                        "overrides": dict(c.overrides),
                        "digest": c.digest,
                    }
                    for c in study.cells
                ],
                "run": {**info, **costs},
                "rows": rows,
            },
            indent=1,
            default=str,
        )
    )
    pngs: dict = {}
    with contextlib.suppress(ImportError):  # matplotlib is the viewer extra's
        pngs = plots(study, rows, results, agg, imp, out)
    md = markdown(study, agg, imp, {**info, **costs}, pngs, rows)
    (out / "study.md").write_text(md)
    return {"markdown": md, "rows": len(rows), "aggregates": agg, "improvement": imp}


def _csv(path: Path, rows: list[dict]) -> None:
    cols: dict[str, None] = {}
    for r in rows:
        cols.update(dict.fromkeys(r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(cols))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})


def _fmt(v, lo, hi, percent: bool) -> str:
    if v is None:
        return "-"
    k = 100.0 if percent else 1.0
    digits = 1 if percent or abs(v) >= 10 else 2
    s = f"{k * v:.{digits}f}"
    if lo is not None and hi is not None:
        s += f" [{k * lo:.{digits}f}, {k * hi:.{digits}f}]"
    return s + (" %" if percent else "")


def markdown(
    study: Study, agg: list[dict], imp: list[dict], info: dict, pngs: dict, rows: list[dict]
) -> str:
    labels = {c.id: c.label for c in study.cells}
    order = [c.id for c in study.cells]
    lines = [f"# Study {study.name}", ""]
    if study.description:
        lines += [study.description.strip(), ""]
    seeds = study.seeds
    lines += [
        f"- command: `{info.get('command', 'wolfpack study ' + str(study.path))}`",
        f"- {len(study.cells)} cells x {len(seeds)} seeds ({_seed_text(seeds)}) x "
        f"{study.episodes:,} episodes; engine {info.get('engine')} with {info.get('jobs')} jobs; "
        f"{info.get('ran')} runs ran, {info.get('kept')} kept from before",
        f"- wall time {info.get('wall_seconds', 0):.0f} s; the runs' own CPU "
        f"{info.get('cpu_seconds_of_runs', 0):.0f} s; load before / after: "
        f"{info.get('load_before', '-')} / {info.get('load_after', '-')}",
        f"- machine: {info.get('machine', '-')}",
        "",
        "Every figure: the IQM over seeds with its 95 % stratified bootstrap interval "
        "(scipy.stats.bootstrap, percentile, 2,000 resamples); censored runs (never reached "
        "within the budget) count as the budget + 1 episodes.",
        "",
        "| cell | overrides |",
        "|---|---|",
    ]
    for c in study.cells:
        over = ", ".join(f"`{k} = {json.dumps(v)}`" for k, v in c.overrides) or "-"
        lines.append(f"| `{c.id}` | {over} |")
    lines.append("")
    by = {(a["cell"], a["check"], a["set"], a["method"], a["policy"], a["metric"]): a for a in agg}

    def cellfmt(key, m: Metric) -> str:
        a = by.get(key)
        if a is None:
            return "-"
        s = _fmt(a["iqm"], a["iqm_lo"], a["iqm_hi"], m.percent)
        return s + (f" ({a['censored']} never)" if a.get("censored") else "")

    first = [m for m in METRICS if m.check == FIRST]
    if any(a["check"] == FIRST for a in agg):
        sp = study.first_phase
        lines += [
            f"## First phase: greedy checks from {sp.starts if sp else 'reference'} "
            f"every {sp.every if sp else '-'} episodes",
            "",
            "| cell | " + " | ".join(m.title for m in first) + " |",
            "|---|" + "---:|" * len(first),
        ]
        for cid in order:
            lines.append(
                f"| {labels[cid]} | "
                + " | ".join(cellfmt((cid, FIRST, "", "", "", m.name), m) for m in first)
                + " |"
            )
        lines.append("")
    second = [m for m in METRICS if m.check == SECOND]
    groups = sorted({(a["set"], a["method"], a["policy"]) for a in agg if a["check"] == SECOND})
    for set_name in dict.fromkeys(g[0] for g in groups):
        lines += [
            f"## Second phase: from every start of `{set_name}`",
            "",
            "| cell | method | policy | " + " | ".join(m.title for m in second) + " |",
            "|---|---|---|" + "---:|" * len(second),
        ]
        for cid in order:
            for s, method, policy in groups:
                if s != set_name:
                    continue
                lines.append(
                    f"| {labels[cid]} | {method} | {policy} | "
                    + " | ".join(
                        cellfmt((cid, SECOND, s, method, policy, m.name), m) for m in second
                    )
                    + " |"
                )
        lines.append("")
    lines += seed_tables(study, rows)
    if imp:
        lines += [
            "## Probability of improvement",
            "",
            "P(X > Y): the chance that a run of X beats a run of Y (ties half; lower is "
            "better for episodes and path ratios), with its 95 % interval.",
            "",
            "| X | Y | check | set / method / policy | metric | P(X > Y) |",
            "|---|---|---|---|---|---:|",
        ]
        for r in imp:
            where = " / ".join(x for x in (r["set"], r["method"], r["policy"]) if x) or "-"
            lines.append(
                f"| {r['x_label']} | {r['y_label']} | {r['check']} | {where} | "
                f"{BY_NAME[r['metric']].title} | "
                f"{_fmt(r['p_value'], r['p_lo'], r['p_hi'], False)} |"
            )
        lines.append("")
    for name, title in (
        ("aggregates", "IQM per cell with 95 % intervals"),
        ("profiles", "Performance profiles"),
        ("curves", "Sample efficiency: the greedy check by episode"),
        ("improvement", "Probability of improvement"),
    ):
        if name in pngs:
            lines += [f"![{title}]({pngs[name]})", ""]
    return "\n".join(lines)


def _med(xs: list) -> str:
    xs = [x for x in xs if x is not None]
    return "-" if not xs else f"{float(np.median(xs)):g}"


def _range(xs: list) -> str:
    xs = [x for x in xs if x is not None]
    return "-" if not xs else f"{min(xs):g}-{max(xs):g}"


def seed_tables(study: Study, rows: list[dict]) -> list[str]:
    """Medians and ranges over seeds, as the earlier study scripts printed them (a run that
    never got there is left out of a median and counted apart)."""
    labels = {c.id: c.label for c in study.cells}
    lines: list[str] = []
    firsts = [r for r in rows if r["check"] == FIRST and "first_delivery" in r]
    if firsts:
        by = study.first_phase.by if study.first_phase else None
        lines += [
            "### First phase per seed: medians and ranges",
            "",
            "| cell | greedy first delivers after (median, range), seeds | "
            + (f"seeds by episode {by} | " if by else "")
            + "delivers at every later check from (median, seeds) | final greedy path "
            "(median, range), seeds delivering | median path / optimum | training "
            "deliveries (median) |",
            "|---|---|" + ("---:|" if by else "") + "---|---|---:|---:|",
        ]
        for c in study.cells:
            rs = [r for r in firsts if r["cell"] == c.id]
            n = len(rs)
            first = [r["first_delivery"] for r in rs if r["first_delivery"] is not None]
            stable = [r["stable_from"] for r in rs if r["stable_from"] is not None]
            paths = [r["final_steps"] for r in rs if r["final_all"]]
            opt = rs[0]["optimum"] if rs else None
            ratio = f"{float(np.median(paths)) / opt:.2f}" if paths and opt else "-"
            cells = [f"{_med(first)} ({_range(first)}), {len(first)}/{n}"]
            if by:
                cells.append(f"{sum(1 for f in first if f <= by)}/{n}")
            cells += [
                f"{_med(stable)} ({len(stable)}/{n})",
                f"{_med(paths)} ({_range(paths)}), {len(paths)}/{n}",
                ratio,
                f"{_med([r['training_deliveries'] for r in rs])}/{study.episodes}",
            ]
            lines.append(f"| {labels[c.id]} | " + " | ".join(cells) + " |")
        lines.append("")
    seconds = [r for r in rows if r["check"] == SECOND]
    if seconds:
        lines += [
            "### Second phase per seed: medians and ranges",
            "",
            "| cell | set | method | policy | delivered (median over seeds) | mean | range "
            "| delivered within 2x the optimum (median) | mean ratio to optimum (median) "
            "| steps answered by the approximator (median) |",
            "|---|---|---|---|---:|---:|---|---:|---:|---:|",
        ]
        groups = list(dict.fromkeys(group_key(r) for r in seconds))
        for c in study.cells:
            for g in groups:
                rs = [r for r in seconds if r["cell"] == c.id and group_key(r) == g]
                if not rs:
                    continue
                rate = [100 * r["delivered_rate"] for r in rs]
                within = [
                    None if r["within_2x_rate"] is None else 100 * r["within_2x_rate"] for r in rs
                ]
                ratio = [r["mean_ratio"] for r in rs]
                share = [100 * r["approximator_share"] for r in rs]
                has_within = any(w is not None for w in within)
                lines.append(
                    f"| {labels[c.id]} | {g[1]} | {g[2]} | {g[3]} | "
                    f"{float(np.median(rate)):.1f} % | {float(np.mean(rate)):.1f} % | "
                    f"{min(rate):.0f}-{max(rate):.0f} % | "
                    + (
                        f"{float(np.median([w for w in within if w is not None])):.1f} %"
                        if has_within
                        else "-"
                    )
                    + f" | {_med(ratio)} | {float(np.median(share)):.0f} % |"
                )
        lines.append("")
    return lines


def _seed_text(seeds) -> str:
    s = list(seeds)
    if s == list(range(s[0], s[0] + len(s))):
        return f"seeds {s[0]}-{s[-1]}" if len(s) > 1 else f"seed {s[0]}"
    return "seeds " + ", ".join(map(str, s))


# -- plots -------------------------------------------------------------------------------------
def plots(study: Study, rows, results, agg, imp, out: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {c.id: c.label for c in study.cells}
    order = [c.id for c in study.cells]
    colors = {cid: plt.cm.tab10(i % 10) for i, cid in enumerate(order)}
    pngs = {}

    # aggregates: one panel per (group, metric) of the main metrics
    panels = []
    for a in agg:
        key = (a["check"], a["set"], a["method"], a["policy"], a["metric"])
        if key not in panels:
            panels.append(key)
    panels = panels[:12]
    if panels:
        cols = min(3, len(panels))
        nrows = (len(panels) + cols - 1) // cols
        fig, axes = plt.subplots(
            nrows, cols, figsize=(4.6 * cols, 0.5 * len(order) * nrows + 1.6 * nrows), squeeze=False
        )
        for ax, key in zip(axes.flat, panels, strict=False):
            m = BY_NAME[key[4]]
            k = 100.0 if m.percent else 1.0
            for i, cid in enumerate(order):
                a = next(
                    (
                        a
                        for a in agg
                        if a["cell"] == cid
                        and (a["check"], a["set"], a["method"], a["policy"], a["metric"]) == key
                    ),
                    None,
                )
                if a is None or a["iqm"] is None:
                    continue
                lo = a["iqm_lo"] if a["iqm_lo"] is not None else a["iqm"]
                hi = a["iqm_hi"] if a["iqm_hi"] is not None else a["iqm"]
                ax.plot(
                    [k * lo, k * hi],
                    [i, i],
                    color=colors[cid],
                    lw=6,
                    alpha=0.5,
                    solid_capstyle="butt",
                )
                ax.plot([k * a["iqm"]], [i], "|", color="black", ms=14)
            ax.set_yticks(range(len(order)), [labels[c] for c in order], fontsize=7)
            ax.set_ylim(-0.7, len(order) - 0.3)
            where = " / ".join(x for x in key[1:4] if x)
            ax.set_title(f"{m.title}" + (f"\n{where}" if where else ""), fontsize=8)
            ax.tick_params(axis="x", labelsize=7)
            ax.grid(axis="x", alpha=0.3)
        for ax in list(axes.flat)[len(panels) :]:
            ax.axis("off")
        fig.suptitle(f"{study.name}: IQM with 95 % stratified bootstrap intervals", fontsize=10)
        fig.tight_layout()
        fig.savefig(out / "aggregates.png", dpi=110)
        plt.close(fig)
        pngs["aggregates"] = "aggregates.png"

    # performance profiles: first-phase efficiency; second phase delivered, tasks = method x policy
    sc = scores(study, rows)
    prof_panels = []
    if any(k[2] == "final_efficiency" for k in sc):
        prof_panels.append(
            ("final greedy efficiency (first phase)", "final_efficiency", FIRST, None)
        )
    for set_name in dict.fromkeys(k[1][1] for k in sc if k[1][0] == SECOND):
        prof_panels.append(
            (
                f"delivered from {set_name} (methods x policies as tasks)",
                "delivered_rate",
                SECOND,
                set_name,
            )
        )
    if prof_panels:
        taus = np.linspace(0, 1, 101)
        fig, axes = plt.subplots(
            1, len(prof_panels), figsize=(4.6 * len(prof_panels), 3.6), squeeze=False
        )
        for ax, (title, name, check, set_name) in zip(axes.flat, prof_panels, strict=True):
            for cid in order:
                tasks = [
                    v
                    for (c, g, n), v in sorted(sc.items(), key=lambda kv: kv[0][1])
                    if c == cid
                    and n == name
                    and g[0] == check
                    and (set_name is None or g[1] == set_name)
                ]
                if not tasks:
                    continue
                p, lo, hi = stats.performance_profile(tasks, taus)
                ax.plot(taus, p, color=colors[cid], label=labels[cid], lw=1.5)
                ax.fill_between(taus, lo, hi, color=colors[cid], alpha=0.15)
            ax.set_xlabel("score tau", fontsize=8)
            ax.set_ylabel("fraction of runs with score > tau", fontsize=8)
            ax.set_title(title, fontsize=8)
            ax.grid(alpha=0.3)
        axes.flat[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "profiles.png", dpi=110)
        plt.close(fig)
        pngs["profiles"] = "profiles.png"

    # sample efficiency: the first phase's check score by episode
    curves = defaultdict(dict)
    for r in results:
        if r["curve"]:
            curves[r["cell"]][r["seed"]] = r["curve"]
    if curves:
        fig, ax = plt.subplots(figsize=(6.4, 3.8))
        for cid in order:
            runs = list(curves.get(cid, {}).values())
            if not runs:
                continue
            n = min(len(c) for c in runs)
            x = [p["episode"] for p in runs[0][:n]]
            mat = np.array([[p["efficiency"] for p in c[:n]] for c in runs])
            p, lo, hi = stats.curve_estimates(mat)
            ax.plot(x, p, color=colors[cid], label=labels[cid], lw=1.5)
            ax.fill_between(x, lo, hi, color=colors[cid], alpha=0.15)
        ax.set_xlabel("training episodes", fontsize=8)
        ax.set_ylabel("greedy check score (IQM over seeds)", fontsize=8)
        ax.set_title(
            f"{study.name}: optimum / steps of the greedy check (0: not delivered)", fontsize=9
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "curves.png", dpi=110)
        plt.close(fig)
        pngs["curves"] = "curves.png"

    if imp:
        shown = imp[:24]
        fig, ax = plt.subplots(figsize=(7.5, 0.32 * len(shown) + 1.4))
        for i, r in enumerate(shown):
            lo = r["p_lo"] if r["p_lo"] is not None else r["p_value"]
            hi = r["p_hi"] if r["p_hi"] is not None else r["p_value"]
            ax.plot(
                [lo, hi],
                [i, i],
                lw=5,
                alpha=0.5,
                color=colors.get(r["y"], "grey"),
                solid_capstyle="butt",
            )
            ax.plot([r["p_value"]], [i], "|", color="black", ms=10)
        ax.axvline(0.5, color="grey", ls=":")
        ticks = [
            f"{r['x_label']} > {r['y_label']}: "
            + BY_NAME[r["metric"]].name
            + (f" ({r['method']}, {r['policy']})" if r["method"] else "")
            for r in shown
        ]
        ax.set_yticks(range(len(shown)), ticks, fontsize=6)
        ax.set_xlim(0, 1)
        ax.set_xlabel("P(X > Y)", fontsize=8)
        ax.set_title(f"{study.name}: probability of improvement, 95 % intervals", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "improvement.png", dpi=110)
        plt.close(fig)
        pngs["improvement"] = "improvement.png"
    return pngs
