"""Every plot fits its text: each PNG the project draws, given a title far wider than its
figure, keeps a margin of background on all four edges (a title cut off at an edge leaves
ink in the outermost pixels)."""

from __future__ import annotations

import numpy as np
from matplotlib import image

from deploy.eval_report import MethodResult
from viewer import plots
from world.arena import Arena, load_arena
from world.grid import load_layout

LONG = (
    "a title much wider than its figure, seed 1: delivered from a random start (kernel), "
    "236 steps, and a little more"
)


def edge_ink(png) -> int:
    """Pixels in the two outermost rows and columns that are not the white background."""
    img = image.imread(png)[..., :3]
    edges = np.concatenate([img[:2].reshape(-1, 3), img[-2:].reshape(-1, 3),
                            img[:, :2].reshape(-1, 3), img[:, -2:].reshape(-1, 3)])  # fmt: skip
    return int((edges < 0.98).any(axis=1).sum())


def grid_result(layout) -> MethodResult:
    start = (1, 1, 0, 3, 1, 0)
    path = (start, (1, 2, 0, 3, 2, 0))
    return MethodResult("kernel", 2, 1, steps=[1], ratios=[1.0], agent_steps=2, paths=[path, path],
                        outcomes=[True, False], episode_steps=[1, 1])  # fmt: skip


def arena_frames() -> list[dict]:
    return [
        {"robots": [[200.0 + 10 * t, 300.0, 90.0], [500.0, 300.0 + 10 * t, 0.0]],
         "box": [1000.0, 1200.0 + 5 * t]}
        for t in range(20)
    ]  # fmt: skip


def test_every_plot_keeps_its_text_inside_the_picture(tmp_path):
    layout = load_layout("paper")
    records = [{"episode": e, "steps": 20 + e % 7, "returns": [float(e % 3), 1.0],
                "delivered": e % 2 == 0, "greedy_steps": 15 if e % 10 == 0 else None}
               for e in range(60)]  # fmt: skip
    methods = [MethodResult("qtable", 2, 1, steps=[12], ratios=[1.1]).to_dict()]
    scene = Arena(load_arena("paper"), 2).scene()
    drawn = {
        "learning": plots.learning_curves(records, tmp_path / "l.png", title=LONG, optimum=11),
        "greedy": plots.greedy_path(
            layout, grid_result(layout).paths[0], tmp_path / "g.png", title=LONG
        ),
        "summary": plots.method_summary(methods, tmp_path / "m.png", title=LONG),
        "study": plots.study_curves(
            {"a": [0.0, 0.5, 1.0]}, tmp_path / "s.png", title=LONG, paper=2
        ),
        "eval": plots.evaluation_paths(
            layout, [grid_result(layout)], tmp_path / "e.png", title=LONG
        ),
        "arena-episode": plots.arena_episode(scene, arena_frames(), tmp_path / "a.png", title=LONG),
    }
    inked = {name: edge_ink(p) for name, p in drawn.items()}
    assert inked == dict.fromkeys(drawn, 0), inked
