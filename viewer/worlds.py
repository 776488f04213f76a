"""How each kind of world is drawn in Rerun, in one place, keyed by the world kind that
``world/info`` and ``world/history`` announce (``grid`` here; the arena adds its own class).

A drawing is built from the world's ``scene`` (what never changes: for the grid its layout),
the run's agent ids and observation space.  It logs the static map once, each batch of
``state`` messages (agents, target, grasp, each agent's path in the current episode,
rewards) and, for every snapshot, an agent's value map; it also names the views that show
them.  Everything here is plain Rerun calls on a given recording: no bus.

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

import itertools
from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.components import LineStrip2DBatch

from bus.messages import WorldState
from learner.wolf_phc import WoLFPHC
from world.spaces import MultiDiscrete

AGENT_COLORS = ((235, 120, 20), (30, 110, 230), (30, 165, 70), (165, 55, 205))
TARGET_COLOR = (215, 35, 35)
CARRIED_COLOR = (245, 190, 0)
FREE_CELL = (250, 250, 250)
HOME_CELL = (200, 232, 200)
OBSTACLE_CELL = (60, 60, 66)
UNVISITED_CELL = (214, 214, 214)
GRASP = ("free", "holds left", "holds right", "holds below", "holds above")
METHOD_COLORS = {"kernel": (200, 40, 160), "mlp": (0, 170, 190)}


PATH_CHUNK = 16


def agent_color(i: int) -> tuple[int, int, int]:
    return AGENT_COLORS[i % len(AGENT_COLORS)]


def _ranges(starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """concatenate(arange(a, b) for a, b in zip(starts, stops)), vectorised."""
    lens = stops - starts
    first = np.repeat(np.cumsum(lens) - lens, lens)
    return np.arange(lens.sum()) - first + np.repeat(starts, lens)


def _send_strips(rec, entity: str, indexes, parts: list, lengths: list) -> None:
    """One line strip per row, from the rows' points and counts (as Arrow, without Python
    loops over points)."""
    flat = np.concatenate(parts).astype(np.float32).reshape(-1)
    offsets = np.concatenate([[0], np.cumsum(np.concatenate(lengths))]).astype(np.int32)
    inner = pa.FixedSizeListArray.from_arrays(
        pa.array(flat), type=LineStrip2DBatch._ARROW_DATATYPE.value_type
    )
    strips = pa.ListArray.from_arrays(
        pa.array(offsets), inner, type=LineStrip2DBatch._ARROW_DATATYPE
    )
    rec.send_columns(entity, indexes=indexes, columns=rr.LineStrips2D.columns(strips=strips))


class GridDrawing:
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
    def log_ticks(self, rec: rr.RecordingStream, states: Sequence[WorldState]) -> None:
        """Agents, target, paths and rewards of consecutive ``state`` messages, as columns."""
        if not states:
            return
        n = len(self.agents)
        b = len(states)
        obs = np.array([self._agents_of(s) for s in states], dtype=np.int64).reshape(b, n, 3)
        xy = np.empty((b, n, 2), dtype=np.float32)
        xy[..., 0] = obs[..., 0] - 0.5
        xy[..., 1] = self.height - obs[..., 1] + 0.5
        grasp = obs[..., 2]
        indexes = [
            rr.TimeColumn("tick", sequence=[s.tick for s in states]),
            rr.TimeColumn("episode", sequence=[s.episode for s in states]),
        ]
        labels = [
            f"{i} {GRASP[g] if 0 <= g < len(GRASP) else g}"
            for row in grasp.tolist()
            for i, g in zip(self.agents, row, strict=True)
        ]
        rec.send_columns(
            "world/agents",
            indexes=indexes,
            columns=rr.Points2D.columns(positions=xy.reshape(-1, 2), labels=labels).partition(
                [n] * b
            ),
        )
        target = np.array([s.frame["target"] for s in states], dtype=np.float32).reshape(b, 2)
        carried = (grasp != 0).all(axis=1)
        rec.send_columns(
            "world/target",
            indexes=indexes,
            columns=rr.Points2D.columns(
                positions=np.stack([target[:, 0] - 0.5, self.height - target[:, 1] + 0.5], 1),
                colors=[CARRIED_COLOR if c else TARGET_COLOR for c in carried.tolist()],
                labels=["carried" if c else "" for c in carried.tolist()],
            ),
        )
        self._log_paths(rec, indexes, states, xy)
        rewards = np.array([s.rewards for s in states], dtype=np.float64).reshape(b, -1)
        for k, i in enumerate(self.agents):
            if k < rewards.shape[1]:
                rec.send_columns(
                    f"reward/{i}",
                    indexes=indexes,
                    columns=rr.Scalars.columns(scalars=rewards[:, k]),
                )

    def _log_paths(self, rec, indexes, states: Sequence[WorldState], xy: np.ndarray) -> None:
        """Each agent's whole path so far in the episode, at every tick, as two strips: the
        path up to its last multiple of PATH_CHUNK steps (``world/paths/<i>``, logged only when
        that changes) and the rest (``.../recent``, at most PATH_CHUNK points, every tick).
        Logging the whole path every tick would cost O(steps^2) per episode; this is exact at
        every tick for O(steps * (PATH_CHUNK + steps / PATH_CHUNK))."""
        b = len(states)
        starts = []  # rows where an episode starts (or the first this viewer sees of one)
        for r, s in enumerate(states):
            if s.episode != self._episode or s.step == 0:
                starts.append(r)
                self._episode = s.episode
        bounds = [*starts, b] if starts and starts[0] == 0 else [0, *starts, b]
        ticks = np.array([s.tick for s in states], dtype=np.int64)
        episodes = np.array([s.episode for s in states], dtype=np.int64)
        c = PATH_CHUNK
        for k, i in enumerate(self.agents):
            pts = xy[:, k, :].copy()
            pts[:, 0] += self._offsets[k]
            recent, recent_lens, head, head_lens, head_rows = [], [], [], [], []
            for lo, hi in itertools.pairwise(bounds):
                if lo in starts:
                    self._paths[k] = np.empty((0, 2), dtype=np.float32)
                    self._heads[k] = 0
                path = self._paths[k] = np.concatenate([self._paths[k], pts[lo:hi]])
                n = np.arange(len(path) - (hi - lo) + 1, len(path) + 1)  # points so far, per row
                h = (n - 1) // c * c + 1  # points in the head
                recent.append(path[_ranges(h - 1, n)])
                recent_lens.append(n - h + 1)
                changed = np.flatnonzero(np.diff(np.concatenate([[self._heads[k]], h])) != 0)
                if len(changed):
                    head.append(path[_ranges(np.zeros(len(changed), np.int64), h[changed])])
                    head_lens.append(h[changed])
                    head_rows.append(lo + changed)
                    self._heads[k] = int(h[-1])
            _send_strips(rec, f"world/paths/{i}/recent", indexes, recent, recent_lens)
            if head:
                rows = np.concatenate(head_rows)
                head_index = [
                    rr.TimeColumn("tick", sequence=ticks[rows]),
                    rr.TimeColumn("episode", sequence=episodes[rows]),
                ]
                _send_strips(rec, f"world/paths/{i}", head_index, head, head_lens)

    # -- value maps -----------------------------------------------------------------------------
    def value_map(
        self, agent: int, learner: WoLFPHC, state: WorldState | None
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
            import matplotlib

            lo, hi = min(values), max(values)
            span = hi - lo if hi > lo else 1.0
            cmap = matplotlib.colormaps["viridis"]
            step = ((-0.35, 0.0), (0.35, 0.0), (0.0, 0.35), (0.0, -0.35), (0.0, 0.0))
            for (x, y), v, a in zip(cells, values, actions, strict=True):
                rgb = cmap(((v - lo) / span) ** 0.5)[:3]  # most values are small
                img[self.height - y, x - 1] = [round(255 * c) for c in rgb]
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
        self, rec: rr.RecordingStream, agent: int, learner: WoLFPHC, state: WorldState | None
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


DRAWINGS: dict[str, type] = {"grid": GridDrawing}
"""World kind -> drawing class.  A new world registers its drawing here."""


def drawing_for(kind: str, scene: dict, agents: Sequence[int], space: MultiDiscrete):
    """The drawing of a world kind; ValueError naming the known kinds for any other."""
    cls = DRAWINGS.get(kind)
    if cls is None:
        raise ValueError(f"no drawing for world kind {kind!r}; known: {sorted(DRAWINGS)}")
    return cls(scene, agents, space)
