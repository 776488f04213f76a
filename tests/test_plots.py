"""Every plot holds what it must and fits it: each PNG the project draws, given a title far
wider than its figure, writes its title, axis labels and legend (the texts every PNG
carries, read back from the file) and keeps a margin of background on all four edges (a
title cut off at an edge leaves ink in the outermost pixels); agent 0 is blue and agent 1
orange in every plot that draws agents."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest
from matplotlib import colors, image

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


def grid_paths(agents: int) -> list:
    """Two paths on the paper's map: ``agents`` agents from the bottom row up one cell,
    holding the target there (sides 1, 2)."""
    cells = [(1, 1), (6, 1)][:agents]
    start = tuple(v for x, y in cells for v in (x, y, 0))
    return [(start, tuple(v for i, (x, y) in enumerate(cells) for v in (x, y + 1, i + 1)))] * 2


def grid_result(agents: int = 2) -> MethodResult:
    paths = grid_paths(agents)
    return MethodResult("kernel", agents, 1, steps=[1], ratios=[1.0], agent_steps=2,
                        paths=paths, outcomes=[True, False], episode_steps=[1, 1])  # fmt: skip


def arena_frames(robots: int = 2) -> list[dict]:
    tracks = [lambda t: [200.0 + 10 * t, 300.0, 90.0], lambda t: [500.0, 300.0 + 10 * t, 0.0]]
    return [{"robots": [f(t) for f in tracks[:robots]], "box": [1000.0, 1200.0 + 5 * t]}
            for t in range(20)]  # fmt: skip


def arena_result(robots: int = 2) -> MethodResult:
    frames = arena_frames(robots)
    return MethodResult("qtable", robots, 1, steps=[19], agent_steps=38, paths=[frames, frames],
                        outcomes=[True, False], episode_steps=[19, 20])  # fmt: skip


def draw_every_plot(tmp_path, agents: int = 2, only=None) -> dict:
    """Every plot of viewer/plots.py (or those named in ``only``), drawn with ``agents``
    agents where it draws agents, titled :data:`LONG`."""
    title = LONG
    layout = load_layout("paper")
    records = [{"episode": e, "steps": 20 + e % 7, "returns": [float(e % 3), 1.0][:agents],
                "delivered": e % 2 == 0, "greedy_steps": 15 if e % 10 == 0 else None}
               for e in range(60)]  # fmt: skip
    methods = [MethodResult("qtable", 2, 1, steps=[12], ratios=[1.1]).to_dict()]
    scene = Arena(load_arena("paper"), 2).scene()
    how = {
        "learning": lambda out: plots.learning_curves(records, out, title=title, optimum=11),
        "greedy": lambda out: plots.greedy_path(layout, grid_paths(agents)[0], out, title=title),
        "summary": lambda out: plots.method_summary(methods, out, title=title),
        "study": lambda out: plots.study_curves({"a": [0.0, 0.5, 1.0]}, out, title=title, paper=2),
        "checks": lambda out: plots.check_curves(
            {"seed 1": {"plain": [(100, 0.0), (200, 50.0)]}}, out, title=title, target=60.0
        ),
        "eval": lambda out: plots.evaluation_paths(layout, [grid_result(agents)], out, title=title),
        "arena-eval": lambda out: plots.arena_paths(scene, [arena_result(agents)], out,
                                                    title=title),
        "arena-episode": lambda out: plots.arena_episode(scene, arena_frames(agents), out,
                                                         title=title),
    }  # fmt: skip
    return {name: draw(tmp_path / f"{name}.png") for name, draw in how.items()
            if only is None or name in only}  # fmt: skip


@pytest.fixture(scope="module")
def drawn(tmp_path_factory) -> dict:
    return draw_every_plot(tmp_path_factory.mktemp("plots"))


def test_every_plot_keeps_its_text_inside_the_picture(drawn):
    inked = {name: edge_ink(p) for name, p in drawn.items()}
    assert inked == dict.fromkeys(drawn, 0), inked


def _words(text: str) -> str:
    return " ".join(text.split())  # titles are wrapped to the figure's width


# what each plot must write, beside its title (all of it, wrapped)
MUST_WRITE = {
    "learning": ["return", "agent 0 (3-episode mean)", "agent 1 (3-episode mean)",
                 "episode", "steps", "training episode steps", "delivered",
                 "greedy policy path", "exact optimum (11)"],
    "greedy": ["target", "target carried", "agent 0", "agent 1"],
    "summary": ["success rate", "0.50", "mean path / optimum (delivered)", "1.10",
                "exact optimum"],
    "study": ["training episodes", "seeds whose greedy policy delivers", "a",
              "paper: converged after 2"],
    "checks": ["seed 1", "episodes", "delivered (%)", "plain"],
    "eval": ["kernel: 1/2 delivered, ratio 1.00"],
    "arena-eval": ["qtable: 1/2 delivered"],
    "arena-episode": [],
}  # fmt: skip


def test_every_plot_writes_its_title_labels_and_legend(drawn):
    for name, png in drawn.items():
        texts = [_words(t) for t in plots.drawn_texts(png)]
        assert LONG in texts, (name, texts)
        missing = [t for t in MUST_WRITE[name] if t not in texts]
        assert not missing, (name, missing, texts)


def hue_pixels(png, colour: str) -> int:
    """Pixels of ``colour``'s hue (within 8 degrees), however pale (alpha over white keeps
    the hue): where a plot drew in that colour."""
    img = image.imread(png)[..., :3].reshape(-1, 3)
    hsv = colors.rgb_to_hsv(img)
    want = colorsys.rgb_to_hsv(*colors.to_rgb(colour))[0]
    off = np.abs((hsv[:, 0] - want + 0.5) % 1.0 - 0.5) * 360.0
    return int(((off < 8.0) & (hsv[:, 1] > 0.08) & (hsv[:, 2] > 0.3)).sum())


AGENT_PLOTS = ("learning", "greedy", "eval", "arena-eval", "arena-episode")


def test_agent_0_is_blue_and_agent_1_orange_in_every_plot(drawn, tmp_path):
    """The README's colours (agent a blue, agent b orange): one agent drawn alone is blue
    with no orange anywhere; with a second one, orange appears."""
    assert plots.agent_colour(0) == "tab:blue" and plots.agent_colour(1) == "tab:orange"
    alone = draw_every_plot(tmp_path, agents=1, only=AGENT_PLOTS)
    for name in AGENT_PLOTS:
        for agents, png in ((1, alone[name]), (2, drawn[name])):
            blue, orange = hue_pixels(png, "tab:blue"), hue_pixels(png, "tab:orange")
            assert blue > 20, (name, agents, blue)
            assert (orange > 20) if agents == 2 else (orange == 0), (name, agents, orange)
