"""The grid's drawing (section 4.1) in Rerun.

Entities (Rerun draws 2-D views with y downwards; the grid is drawn home row on top)::

    world/map                 the cells as an image: free, home row, obstacles (static)
    world/grid                cell borders (static)
    world/agents              one point per agent, labelled with its grasp (tick)
    world/target              the target, gold once every agent holds it (tick)
    world/paths/<i>           agent i's path in the current episode (tick): up to its last
                              multiple of 16 steps, and the rest in world/paths/<i>/recent
    world/queries             agents' cells in the last state the approximator was asked about
    reward/<i>                agent i's reward of the step into the tick (tick)
    q/<i>/values              max_a Q_i over agent i's own cells, teammates fixed where they are
    q/<i>/policy              the greedy action (eq. 26) in each of those cells
    q/<i>/scene/*             the teammates (where they are, fixed) and the target in that view

A value map is redrawn, at the tick of the state it uses, whenever a snapshot brings a new
Q-table or the teammates or the target have moved since it was last drawn.
"""

from __future__ import annotations

from collections.abc import Sequence
from operator import itemgetter

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from bus.run import StateColumns, WorldState
from viewer.qtable import QValues
from viewer.worlds.common import (
    CARRIED_COLOR,
    METHOD_COLORS,
    TARGET_COLOR,
    UNVISITED_CELL,
    Drawing,
    agent_color,
    int_array,
    lists_of,
    value_colors,
)
from world.spaces import MultiDiscrete

FREE_CELL = (250, 250, 250)
HOME_CELL = (200, 232, 200)
OBSTACLE_CELL = (60, 60, 66)
GRASP = ("free", "holds left", "holds right", "holds below", "holds above")
FRAME_KEYS = ("cells", "grasps", "target")


class GridDrawing(Drawing):
    """The transport grid of section 4.1: cells, home row, obstacles, agents, target."""

    kind = "grid"

    def __init__(self, scene: dict, agents: Sequence[int], space: MultiDiscrete) -> None:
        try:
            self.width = int(scene["width"])
            self.height = int(scene["height"])
            self.home_row = int(scene["home_row"])
            self.target = tuple(int(v) for v in scene["target"])
            self.obstacles = frozenset(tuple(int(v) for v in c) for c in scene["obstacles"])
            self.starts = [tuple(int(v) for v in c) for c in scene["starts"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"a grid scene needs width, height, home_row, target, obstacles, starts: {exc!r}"
            ) from None
        if not (0 < self.width <= 64 and 0 < self.height <= 64):
            raise ValueError(f"grid scene of {self.width} x {self.height} cells")
        self.agents = list(agents)
        self.space = space
        if len(space.low) != 3 * len(self.agents) or len(self.starts) < len(self.agents):
            raise ValueError("the grid scene does not match the run's agents and space")
        n = len(self.agents)
        # paths of two agents on the same cells are drawn side by side, not on top
        self._offsets = [(k - (n - 1) / 2) * 0.12 for k in range(n)]
        self._paths = [np.empty((0, 2), dtype=np.float32) for _ in range(n)]
        self._heads = [0] * n  # points in each agent's last logged head strip
        self._grasps: tuple[int, ...] | None = None  # the grasps last labelled
        self._episode: int | None = None

    # -- the grid's frame: the one place a ``state`` message is read -------------------------
    def check(self, state: WorldState) -> None:
        """ValueError unless ``state`` is a grid state of this run: its ``frame`` holds
        ``cells`` [[x, y], ...] and ``grasps`` [g, ...] of every agent and the ``target``
        [x, y], all on the grid."""
        f = state.frame
        cells, grasps, target = f.get("cells"), f.get("grasps"), f.get("target")
        n = len(self.agents)
        if state.world != self.kind:
            raise ValueError(f"a {state.world!r} state in a {self.kind} run")
        shaped = isinstance(cells, list) and isinstance(grasps, list) and isinstance(target, list)
        if not shaped or len(cells) != n or len(grasps) != n:
            raise ValueError("a grid frame holds cells and grasps of every agent and a target")
        for c in [*cells, target]:
            ok = isinstance(c, list) and len(c) == 2 and all(v.__class__ is int for v in c)
            if not ok or not (1 <= c[0] <= self.width and 1 <= c[1] <= self.height):
                raise ValueError(f"cell {c!r} is not on the {self.width} x {self.height} grid")
        if not all(g.__class__ is int and 0 <= g < len(GRASP) for g in grasps):
            raise ValueError(f"grasps {grasps!r} outside 0..{len(GRASP) - 1}")

    def frame_arrays(self, cols: StateColumns) -> dict[str, np.ndarray]:
        """The frames of ``cols`` as arrays, ``cells`` (rows, agents, 2), ``grasps`` (rows,
        agents) and ``target`` (rows, 2); ValueError unless every row passes :meth:`check`
        (the same checks, once per column; the message does not say which row)."""
        if cols.world != self.kind:
            raise ValueError(f"a {cols.world!r} state in a {self.kind} run")
        n, b, frames = len(self.agents), len(cols), cols.frames
        try:
            cells, grasps, target = (list(map(itemgetter(k), frames)) for k in FRAME_KEYS)
        except KeyError:
            msg = "a grid frame holds cells and grasps of every agent and a target"
            raise ValueError(msg) from None
        where = int_array(lists_of(lists_of(cells, n, "cells"), 2, "a cell"), "cells")
        where = where.reshape(b, n, 2)
        target = int_array(lists_of(target, 2, "target"), "target").reshape(b, 2)
        for xy in (where.reshape(-1, 2), target):
            if not ((xy >= 1).all() and (xy[:, 0] <= self.width).all()
                    and (xy[:, 1] <= self.height).all()):  # fmt: skip
                raise ValueError(f"a cell is not on the {self.width} x {self.height} grid")
        grasp = int_array(lists_of(grasps, n, "grasps"), "grasps").reshape(b, n)
        if not ((grasp >= 0).all() and (grasp < len(GRASP)).all()):
            raise ValueError(f"grasps outside 0..{len(GRASP) - 1}")
        return {"cells": where, "grasps": grasp, "target": target}

    @staticmethod
    def _agents_of(state: WorldState) -> list[tuple[int, int, int]]:
        f = state.frame
        return [(c[0], c[1], g) for c, g in zip(f["cells"], f["grasps"], strict=True)]

    # -- coordinates: cell (x, y), 1-based, y up -> Rerun 2-D, y down -------------------------
    def center(self, x: float, y: float) -> tuple[float, float]:
        return (x - 0.5, self.height - y + 0.5)

    # -- static ---------------------------------------------------------------------------------
    def _cells_image(self, fill: tuple[int, int, int] = FREE_CELL) -> np.ndarray:
        img = np.empty((self.height, self.width, 3), dtype=np.uint8)
        img[:] = fill
        if 1 <= self.home_row <= self.height:
            img[self.height - self.home_row, :] = HOME_CELL
        for x, y in self.obstacles:
            img[self.height - y, x - 1] = OBSTACLE_CELL
        return img

    def _grid_lines(self) -> rr.LineStrips2D:
        w, h = self.width, self.height
        lines = [[(x, 0), (x, h)] for x in range(w + 1)] + [[(0, y), (w, y)] for y in range(h + 1)]
        return rr.LineStrips2D(lines, colors=(150, 150, 150), radii=0.015, draw_order=5.0)

    def log_static(self, rec: rr.RecordingStream) -> None:
        image = rr.Image(self._cells_image(), magnification_filter="Nearest", draw_order=0.0)
        rec.log("world/map", image, static=True)
        rec.log("world/grid", self._grid_lines(), static=True)
        colors = [agent_color(i) for i in self.agents]
        rec.log(
            "world/agents",
            rr.Points2D.from_fields(colors=colors, radii=0.3, draw_order=40.0),
            static=True,
        )
        rec.log("world/target", rr.Points2D.from_fields(radii=0.4, draw_order=30.0), static=True)
        for i in self.agents:
            style = rr.LineStrips2D.from_fields(colors=agent_color(i), radii=0.07, draw_order=20.0)
            rec.log(f"world/paths/{i}", style, static=True)
            rec.log(f"world/paths/{i}/recent", style, static=True)
            rec.log(
                f"reward/{i}",
                rr.SeriesLines(colors=agent_color(i), names=f"agent {i}"),
                static=True,
            )
            rec.log(f"q/{i}/grid", self._grid_lines(), static=True)
            # grey until the first snapshot: at the start of both timelines (not static, or it
            # would hide every later map)
            blank = rr.Image(self._cells_image(UNVISITED_CELL), magnification_filter="Nearest",
                             draw_order=0.0)  # fmt: skip
            rec.set_time("tick", sequence=0)
            rec.set_time("episode", sequence=0)
            rec.log(f"q/{i}/values", blank)
            rec.reset_time()

    # -- per tick -------------------------------------------------------------------------------
    def log_ticks(
        self, rec: rr.RecordingStream, cols: StateColumns, arrays: dict | None = None
    ) -> None:
        """Agents, target, paths and rewards of consecutive states, as columns (``arrays``:
        their :meth:`frame_arrays`, if already read)."""
        if not len(cols):
            return
        arrays = arrays if arrays is not None else self.frame_arrays(cols)
        n = len(self.agents)
        b = len(cols)
        cells, grasp = arrays["cells"], arrays["grasps"]
        xy = np.empty((b, n, 2), dtype=np.float32)
        xy[..., 0] = cells[..., 0] - 0.5
        xy[..., 1] = self.height - cells[..., 1] + 0.5
        indexes = [
            rr.TimeColumn("tick", sequence=cols.tick),
            rr.TimeColumn("episode", sequence=cols.episode),
        ]
        rec.send_columns(
            "world/agents",
            indexes=indexes,
            columns=rr.Points2D.columns(positions=xy.reshape(-1, 2)).partition([n] * b),
        )
        target = arrays["target"].astype(np.float32)
        rec.send_columns(
            "world/target",
            indexes=indexes,
            columns=rr.Points2D.columns(
                positions=np.stack([target[:, 0] - 0.5, self.height - target[:, 1] + 0.5], 1)
            ),
        )
        # grasps change a few times an episode: their labels and the target's colour are
        # logged only on the ticks where they change (latest-at carries them in between)
        moved = np.empty(b, dtype=bool)
        moved[1:] = (grasp[1:] != grasp[:-1]).any(axis=1)
        moved[0] = tuple(grasp[0].tolist()) != self._grasps
        self._grasps = tuple(grasp[-1].tolist())
        changed = np.flatnonzero(moved)
        if len(changed):
            rows = grasp[changed].tolist()
            at = [
                rr.TimeColumn("tick", sequence=cols.tick[changed]),
                rr.TimeColumn("episode", sequence=cols.episode[changed]),
            ]
            names = [
                [f"{i} {GRASP[g]}" for i, g in zip(self.agents, row, strict=True)] for row in rows
            ]
            labels = [name for row in names for name in row]
            agents = rr.Points2D.columns(labels=labels).partition([n] * len(rows))
            rec.send_columns("world/agents", indexes=at, columns=agents)
            carried = [all(row) for row in rows]
            target = rr.Points2D.columns(
                colors=[CARRIED_COLOR if c else TARGET_COLOR for c in carried],
                labels=["carried" if c else "" for c in carried],
            )
            rec.send_columns("world/target", indexes=at, columns=target)
        self._log_paths(rec, indexes, cols, xy)
        rewards = cols.rewards
        for k, i in enumerate(self.agents):
            if k < rewards.shape[1]:
                rec.send_columns(
                    f"reward/{i}",
                    indexes=indexes,
                    columns=rr.Scalars.columns(scalars=rewards[:, k]),
                )

    # -- value maps -----------------------------------------------------------------------------
    def value_map(
        self, agent: int, learner: QValues, state: WorldState | None
    ) -> tuple[np.ndarray, list, list, list]:
        """(image, arrow origins, arrow vectors, labels): max_a Q of agent ``agent`` over each
        of its own cells (free, not holding), every teammate fixed where it is in ``state``
        (with its grasp; at its start cell, free, before any state), and the greedy action
        (eq. 26) there.  Cells whose state the Q-table never visited stay grey."""
        k = self.agents.index(agent)
        n = len(self.agents)
        if state is not None:
            fixed = self._agents_of(state)
            target = tuple(state.frame["target"])
        else:
            fixed = [(*self.starts[m], 0) for m in range(n)]
            target = self.target
        taken = {(x, y) for m, (x, y, _) in enumerate(fixed) if m != k}
        img = self._cells_image(UNVISITED_CELL)
        cells, values, actions = [], [], []
        for x in range(1, self.width + 1):
            for y in range(1, self.height + 1):
                c = (x, y)
                if c in self.obstacles or c == target or c in taken:
                    continue
                obs: list[int] = []
                for m in range(n):
                    obs += (x, y, 0) if m == k else fixed[m]
                try:
                    s = self.space.index(obs)
                except ValueError:
                    continue
                if not learner.has_state(s):
                    continue
                cells.append(c)
                values.append(float(np.max(learner.q_values(s))))
                actions.append(learner.greedy_action(s))
        origins, vectors, labels = [], [], []
        if values:
            where = np.array(cells, dtype=np.int64)
            img[self.height - where[:, 1], where[:, 0] - 1] = value_colors(values)
            step = ((-0.35, 0.0), (0.35, 0.0), (0.0, 0.35), (0.0, -0.35), (0.0, 0.0))
            for (x, y), v, a in zip(cells, values, actions, strict=True):
                origins.append(self.center(x, y))
                vectors.append(step[a] if 0 <= a < len(step) else (0.0, 0.0))
                labels.append(f"{v:.2f}")
        return img, origins, vectors, labels

    def value_context(self, agent: int, state: WorldState | None) -> tuple:
        """What a value map of ``agent`` depends on besides the Q-table (redraw if changed)."""
        if state is None:
            return ()
        k = self.agents.index(agent)
        mates = tuple(a for m, a in enumerate(self._agents_of(state)) if m != k)
        return (mates, tuple(state.frame["target"]))

    def log_values(
        self, rec: rr.RecordingStream, agent: int, learner: QValues, state: WorldState | None
    ) -> int:
        """Log agent ``agent``'s value map, its teammates and the target at the recording's
        current time; returns the number of cells it covers."""
        img, origins, vectors, labels = self.value_map(agent, learner, state)
        rec.log(f"q/{agent}/values", rr.Image(img, magnification_filter="Nearest", draw_order=0.0))
        arrows = rr.Arrows2D(
            origins=origins,
            vectors=vectors,
            labels=labels,
            colors=(250, 250, 250),
            radii=0.04,
            draw_order=35.0,
        )
        rec.log(f"q/{agent}/policy", arrows if origins else rr.Clear(recursive=False))
        k = self.agents.index(agent)
        if state is not None:
            here = self._agents_of(state)
            mates = [(j, *here[m]) for m, j in enumerate(self.agents) if m != k]
            target = state.frame["target"]
        else:
            mates = [(j, *self.starts[m], 0) for m, j in enumerate(self.agents) if m != k]
            target = self.target
        if mates:
            points = rr.Points2D(
                [self.center(x, y) for _, x, y, _ in mates],
                colors=[agent_color(j) for j, *_ in mates],
                radii=0.3,
                labels=[
                    f"{j} {GRASP[g] if 0 <= g < len(GRASP) else g} (fixed)" for j, _, _, g in mates
                ],
                draw_order=40.0,
            )
            rec.log(f"q/{agent}/scene/teammates", points)
        rec.log(
            f"q/{agent}/scene/target",
            rr.Points2D(
                [self.center(*target)],
                colors=TARGET_COLOR,
                radii=0.4,
                labels="target",
                draw_order=30.0,
            ),
        )
        return len(origins)

    # -- approximator queries -------------------------------------------------------------------
    def log_queries(self, rec: rr.RecordingStream, method: str, states) -> None:
        """The agents' cells in each state the approximator was asked about."""
        n = len(self.agents)
        cells = [
            self.center(s[3 * k], s[3 * k + 1]) for s in states if len(s) == 3 * n for k in range(n)
        ]
        if cells:
            color = METHOD_COLORS.get(method, (120, 120, 120))
            points = rr.Points2D(
                cells, colors=color, radii=0.12, labels=f"asked {method}", draw_order=45.0
            )
            rec.log("world/queries", points)

    # -- views ----------------------------------------------------------------------------------
    def world_view(self) -> rrb.Spatial2DView:
        return rrb.Spatial2DView(
            origin="world",
            name="World: agents, target, paths this episode",
            visual_bounds=rrb.VisualBounds2D(x_range=[0, self.width], y_range=[0, self.height]),
        )

    def value_views(self) -> list[rrb.Spatial2DView]:
        return [
            rrb.Spatial2DView(
                origin=f"q/{i}",
                name=f"Agent {i}: max Q, greedy action (teammate fixed)",
                visual_bounds=rrb.VisualBounds2D(x_range=[0, self.width], y_range=[0, self.height]),
            )
            for i in self.agents
        ]
