"""PNG plots of runs and studies (matplotlib, headless).

``learning_curves`` draws one run's ``episodes.jsonl``: steps per episode (with the exact
optimum), deliveries, and, for in-process runs, when the greedy joint policy delivers.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, out: Path) -> Path:
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def learning_curves(records: Sequence[dict], out: Path, *, title: str, optimum: int | None):
    """Steps per training episode, deliveries, and greedy-policy checks, as one PNG."""
    plt = _pyplot()
    ep = [r["episode"] + 1 for r in records]
    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=110)
    ax.plot(ep, [r["steps"] for r in records], color="0.6", lw=1, label="training episode steps")
    delivered = [(e, r["steps"]) for e, r in zip(ep, records, strict=True) if r["delivered"]]
    if delivered:
        ax.scatter(
            *zip(*delivered, strict=True), s=10, color="tab:blue", label="delivered", zorder=3
        )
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
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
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


def evaluation_paths(layout, results, out: Path, *, title: str):
    """Per method, the map (obstacles, target, home row) with every delivered greedy path
    drawn on it (the paper's Figures 6-7) and the starts that failed marked x."""
    plt = _pyplot()
    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.2), dpi=110, squeeze=False)
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:purple")
    for ax, res in zip(axes[0], results, strict=True):
        ax.set_xlim(0.5, layout.width + 0.5)
        ax.set_ylim(0.5, layout.height + 0.5)
        ax.set_aspect("equal")
        ax.axhspan(layout.home_row - 0.5, layout.home_row + 0.5, color="0.85", zorder=0)
        for x, y in layout.obstacles:
            ax.add_patch(plt.Rectangle((x - 0.5, y - 0.5), 1, 1, color="0.25", zorder=1))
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
                            color=colours[i % 4], alpha=0.15, lw=1.5, zorder=3)  # fmt: skip
                else:
                    ax.scatter([xs[0]], [ys[0]], marker="x", color=colours[i % 4], s=30, zorder=4)
        d = res.to_dict()
        ax.set_title(
            f"{res.method}: {res.delivered}/{res.starts} delivered"
            + (f", ratio {d['mean_ratio']:.2f}" if d["mean_ratio"] else ""),
            fontsize=9,
        )
        ax.set_xticks(range(1, layout.width + 1))
        ax.set_yticks(range(1, layout.height + 1))
        ax.tick_params(labelsize=7)
    fig.suptitle(title, fontsize=10)
    return _save(plt, fig, out)
