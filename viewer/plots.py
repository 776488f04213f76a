"""PNG plots of runs and studies (matplotlib, headless).

``learning_curves`` draws one run's ``episodes.jsonl``: every agent's return and the steps
per episode (with the exact optimum), deliveries, and, for in-process runs, when the greedy
joint policy delivers; ``greedy_path`` the final greedy path on the map; ``method_summary``
and ``evaluation_paths`` an evaluation's success rates, path ratios and delivered paths;
``check_curves`` a study's greedy checks per seed and variant.

Every agent has one colour in every plot (:func:`agent_colour`: agent 0 blue, agent 1
orange, ...), and every PNG carries the texts it draws (titles, axis labels, legend entries,
annotations) as its ``Description`` (a JSON list, :func:`drawn_texts`), for searching and
for tests that read a plot back.
"""

from __future__ import annotations

import json
import math
import textwrap
from collections.abc import Sequence
from pathlib import Path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, out: Path) -> Path:
    """Save ``fig`` as a PNG whose bounds take in all of its text (titles wrapped to the
    figure's width first), with a margin on every side; its texts in the PNG's
    ``Description``."""
    width_pt = fig.get_figwidth() * 72
    for text in [*fig.texts, *(ax.title for ax in fig.axes)]:  # suptitle, axes titles
        if text.get_text():
            per_line = max(20, int(width_pt / (0.55 * text.get_fontsize())))
            text.set_text(textwrap.fill(text.get_text(), per_line))
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight", pad_inches=0.15,
                metadata={"Description": json.dumps(_texts_of(fig))})  # fmt: skip
    plt.close(fig)
    return out


def _texts_of(fig) -> list[str]:
    """What ``fig`` writes: its suptitle and other figure texts, then per visible axes its
    title, axis labels, annotations and legend entries."""
    artists = list(fig.texts)
    for ax in fig.axes:
        if ax.get_visible():
            artists += [ax.title, ax.xaxis.label, ax.yaxis.label, *ax.texts]
            if ax.get_legend() is not None:
                artists += ax.get_legend().get_texts()
    return [t.get_text() for t in artists if t.get_visible() and t.get_text()]


def drawn_texts(png: Path) -> list[str]:
    """The texts a PNG of this module draws (its ``Description``), in drawing order."""
    from PIL import Image

    with Image.open(png) as img:
        return json.loads(img.text["Description"])


AGENT_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink",
                 "tab:olive", "tab:cyan")  # fmt: skip


def agent_colour(i: int) -> str:
    """Agent ``i``'s colour in every plot: 0 blue, 1 orange, 2 green, ..."""
    return AGENT_COLOURS[i % len(AGENT_COLOURS)]


def _moving_average(values: Sequence[float], width: int) -> list[float]:
    out, acc = [], 0.0
    for i, v in enumerate(values):
        acc += v
        if i >= width:
            acc -= values[i - width]
        out.append(acc / min(i + 1, width))
    return out


def learning_curves(records: Sequence[dict], out: Path, *, title: str, optimum: int | None):
    """One run's learning curves as one PNG: every agent's return per episode (points, and a
    moving average), and below the steps of each training episode with deliveries, the
    greedy policy's path where it was checked, and the exact optimum."""
    plt = _pyplot()
    ep = [r["episode"] + 1 for r in records]
    fig, (top, ax) = plt.subplots(2, 1, figsize=(8, 6.4), dpi=110, sharex=True,
                                  gridspec_kw={"height_ratios": [2, 3]})  # fmt: skip
    n_agents = len(records[0]["returns"]) if records else 0
    width = max(1, min(50, len(records) // 20))
    for i in range(n_agents):
        ret = [r["returns"][i] for r in records]
        c = agent_colour(i)
        top.scatter(ep, ret, s=4, color=c, alpha=0.25, lw=0)
        label = f"agent {i}" + (f" ({width}-episode mean)" if width > 1 else "")
        top.plot(ep, _moving_average(ret, width), color=c, lw=1.5, label=label)
    top.set_ylabel("return")
    top.set_title(title)
    if n_agents:
        top.legend(loc="lower right", fontsize=8)
    ax.plot(ep, [r["steps"] for r in records], color="0.6", lw=1, label="training episode steps")
    delivered = [(e, r["steps"]) for e, r in zip(ep, records, strict=True) if r["delivered"]]
    if delivered:
        ax.scatter(*zip(*delivered, strict=True), s=10, color="black", label="delivered", zorder=3)
    greedy = [(e, r["greedy_steps"]) for e, r in zip(ep, records, strict=True)
              if r.get("greedy_steps")]  # fmt: skip
    if greedy:
        ax.plot(*zip(*greedy, strict=True), color="tab:green", lw=1.5, marker=".",
                label="greedy policy path")  # fmt: skip
    if optimum:
        ax.axhline(optimum, color="tab:red", ls="--", lw=1, label=f"exact optimum ({optimum})")
    ax.set_yscale("log")
    ax.set_xlabel("episode")
    ax.set_ylabel("steps")
    ax.legend(loc="upper right", fontsize=8)
    return _save(plt, fig, out)


def _draw_map(plt, ax, layout) -> None:
    """The grid's map on ``ax``: cells as unit squares, the home row, the obstacles."""
    ax.set_xlim(0.5, layout.width + 0.5)
    ax.set_ylim(0.5, layout.height + 0.5)
    ax.set_aspect("equal")
    ax.axhspan(layout.home_row - 0.5, layout.home_row + 0.5, color="0.85", zorder=0)
    for x, y in layout.obstacles:
        ax.add_patch(plt.Rectangle((x - 0.5, y - 0.5), 1, 1, color="0.25", zorder=1))
    ax.set_xticks(range(1, layout.width + 1))
    ax.set_yticks(range(1, layout.height + 1))
    ax.tick_params(labelsize=7)


def greedy_path(layout, path: Sequence[Sequence[int]], out: Path, *, title: str):
    """The greedy joint path on the map (the paper's Figure 4): each agent's route from its
    start (circle) to where it delivers (square), the target's start and its carried route."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 4.8), dpi=110)
    _draw_map(plt, ax, layout)
    tx, ty = layout.target
    ax.add_patch(plt.Rectangle((tx - 0.4, ty - 0.4), 0.8, 0.8, color="tab:red", alpha=0.5,
                               zorder=2, label="target"))  # fmt: skip
    k = len(path[0]) // 3 if path else 0
    offsets = {1: (1, 0), 2: (-1, 0), 3: (0, 1), 4: (0, -1)}
    carried = [(o[0] + offsets[o[2]][0], o[1] + offsets[o[2]][1]) for o in path
               if k and all(o[3 * i + 2] for i in range(k))]  # fmt: skip
    if carried:
        ax.plot(*zip(*carried, strict=True), color="tab:red", lw=4, alpha=0.6, zorder=3,
                label="target carried")  # fmt: skip
    for i in range(k):
        jitter = (i - (k - 1) / 2) * 0.12
        xs = [o[3 * i] + jitter for o in path]
        ys = [o[3 * i + 1] + jitter for o in path]
        c = agent_colour(i)
        ax.plot(xs, ys, color=c, lw=2, marker=".", zorder=4, label=f"agent {i}")
        ax.scatter(xs[:1], ys[:1], s=80, color=c, marker="o", zorder=5)
        ax.scatter(xs[-1:], ys[-1:], s=80, color=c, marker="s", zorder=5)
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    return _save(plt, fig, out)


def method_summary(methods: Sequence[dict], out: Path, *, title: str):
    """Success rate and mean path ratio to the exact optimum per method (an evaluation's
    ``methods`` entries), side by side."""
    plt = _pyplot()
    names = [m["method"] for m in methods]
    fig, (a, b) = plt.subplots(1, 2, figsize=(8, 3.4), dpi=110)
    a.bar(names, [m["success_rate"] or 0.0 for m in methods], color="tab:blue")
    a.set_ylim(0, 1.05)
    a.set_ylabel("success rate")
    ratios = [m["mean_ratio"] or 0.0 for m in methods]
    b.bar(names, ratios, color="tab:green")
    b.axhline(1.0, color="tab:red", ls="--", lw=1, label="exact optimum")
    b.set_ylabel("mean path / optimum (delivered)")
    b.legend(fontsize=8)
    for ax, vals in ((a, [m["success_rate"] or 0.0 for m in methods]), (b, ratios)):
        for x, v in enumerate(vals):
            ax.text(x, v, f"{v:.2f}", ha="center", va="bottom", fontsize=8)
    fig.suptitle(title, fontsize=10)
    return _save(plt, fig, out)


def study_curves(curves: dict[str, list[float]], out: Path, *, title: str, paper: int | None):
    """Per reading, the fraction of seeds whose greedy policy delivers after each episode."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=110)
    for label, ys in curves.items():
        ax.plot(range(1, len(ys) + 1), ys, lw=1.8, label=label)
    if paper:
        ax.axvline(paper, color="0.3", ls=":", lw=1, label=f"paper: converged after {paper}")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("seeds whose greedy policy delivers")
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=8)
    return _save(plt, fig, out)


def check_curves(
    panels: dict[str, dict[str, Sequence[tuple[int, float]]]],
    out: Path,
    *,
    title: str,
    target: float | None = None,
    ylabel: str = "delivered (%)",
):
    """One panel per key of ``panels`` (a seed), a line per variant through its checks
    (episodes, value), the target as a dotted line."""
    plt = _pyplot()
    n = len(panels)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.3 * rows), dpi=110,
                             squeeze=False, sharey=True)  # fmt: skip
    for ax, (name, lines) in zip(axes.flat, panels.items(), strict=False):
        for label, points in lines.items():
            ax.plot([p[0] for p in points], [p[1] for p in points], marker="o", ms=3, lw=1.6,
                    label=label)  # fmt: skip
        if target is not None:
            ax.axhline(target, color="0.3", ls=":", lw=1)
        ax.set_title(name)
        ax.set_xlabel("episodes")
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel(ylabel)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    return _save(plt, fig, out)


def evaluation_paths(layout, results, out: Path, *, title: str):
    """Per method, the map (obstacles, target, home row) with every delivered greedy path
    drawn on it (the paper's Figures 6-7) and the starts that failed marked x."""
    plt = _pyplot()
    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.2), dpi=110, squeeze=False)
    for ax, res in zip(axes[0], results, strict=True):
        _draw_map(plt, ax, layout)
        tx, ty = layout.target
        ax.add_patch(plt.Rectangle((tx - 0.4, ty - 0.4), 0.8, 0.8, color="tab:red", zorder=2))
        for path, ok in zip(res.paths, res.outcomes, strict=True):
            k = len(path[0]) // 3
            for i in range(k):
                xs = [o[3 * i] for o in path]
                ys = [o[3 * i + 1] for o in path]
                if ok:
                    jitter = (i - (k - 1) / 2) * 0.12
                    ax.plot([x + jitter for x in xs], [y + jitter for y in ys],
                            color=agent_colour(i), alpha=0.15, lw=1.5, zorder=3)  # fmt: skip
                else:
                    ax.scatter([xs[0]], [ys[0]], marker="x", color=agent_colour(i), s=30, zorder=4)
        d = res.to_dict()
        ax.set_title(
            f"{res.method}: {res.delivered}/{res.starts} delivered"
            + (f", ratio {d['mean_ratio']:.2f}" if d["mean_ratio"] else ""),
            fontsize=9,
        )
    fig.suptitle(title, fontsize=10)
    return _save(plt, fig, out)


def _arena_room(ax, plt, scene: dict) -> None:
    """The arena's room on ``ax``: walls, obstacles, the box's start, the goal region (mm)."""
    w, h = scene["width"], scene["height"]
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_aspect("equal")
    ax.add_patch(plt.Rectangle((0, 0), w, h, fill=False, lw=2, color="0.2"))
    gx0, gx1, gy0, gy1 = scene["goal"]
    ax.add_patch(plt.Rectangle((gx0, gy0), gx1 - gx0, gy1 - gy0, color="0.85", zorder=0))
    for poly in scene["obstacles"]:
        ax.add_patch(plt.Polygon(poly, closed=True, color="0.3", zorder=1))
    tx0, tx1, ty0, ty1 = scene["target"]
    ax.add_patch(plt.Rectangle((tx0, ty0), tx1 - tx0, ty1 - ty0, fill=False, ls="--",
                               color="tab:red", zorder=2))  # fmt: skip
    ax.tick_params(labelsize=7)


def arena_path(ax, plt, scene: dict, frames: Sequence[dict], *, alpha: float = 0.8) -> None:
    """One arena episode from its frames: each robot's track (a circle at its start, its
    heading there), the box's track, and where they ended."""
    r = scene["robot_radius"]
    n = len(frames[0]["robots"])
    for i in range(n):
        xs = [f["robots"][i][0] for f in frames]
        ys = [f["robots"][i][1] for f in frames]
        c = agent_colour(i)
        ax.plot(xs, ys, color=c, alpha=alpha, lw=1.2, zorder=3)
        x0, y0, h0 = frames[0]["robots"][i]
        ax.add_patch(plt.Circle((x0, y0), r, fill=False, color=c, lw=1, zorder=4))
        ax.plot([x0, x0 + r * math.cos(math.radians(h0))],
                [y0, y0 + r * math.sin(math.radians(h0))], color=c, lw=1, zorder=4)  # fmt: skip
        x1, y1, _ = frames[-1]["robots"][i]
        ax.add_patch(plt.Circle((x1, y1), r, color=c, alpha=0.5, zorder=4))
    bx = [f["box"][0] for f in frames]
    by = [f["box"][1] for f in frames]
    ax.plot(bx, by, color="tab:red", lw=2, alpha=alpha, zorder=3)


def arena_paths(scene: dict, results, out: Path, *, title: str):
    """Per method, the room with every start's greedy episode (tracks of robots and box;
    the starts that did not deliver in grey), like the paper's Figures 10-12."""
    plt = _pyplot()
    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 5.0), dpi=110, squeeze=False)
    for ax, res in zip(axes[0], results, strict=True):
        _arena_room(ax, plt, scene)
        for frames, ok in zip(res.paths, res.outcomes, strict=True):
            if ok:
                arena_path(ax, plt, scene, frames, alpha=0.7)
            else:  # the track in grey, the start marked x
                for i, (x, y, _) in enumerate(frames[0]["robots"]):
                    xs = [f["robots"][i][0] for f in frames]
                    ys = [f["robots"][i][1] for f in frames]
                    ax.plot(xs, ys, color="0.6", lw=0.8, alpha=0.5, zorder=2)
                    ax.scatter([x], [y], marker="x", color="0.4", s=20, zorder=4)
        ax.set_title(f"{res.method}: {res.delivered}/{res.starts} delivered", fontsize=9)
    fig.suptitle(title, fontsize=10)
    return _save(plt, fig, out)


def arena_episode(scene: dict, frames: Sequence[dict], out: Path, *, title: str):
    """One arena episode (a delivered path, say) as its own PNG."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(3.8, 5.8), dpi=120)
    _arena_room(ax, plt, scene)
    arena_path(ax, plt, scene, frames)
    ax.set_title(title, fontsize=9)
    return _save(plt, fig, out)
