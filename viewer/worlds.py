"""How each kind of world is drawn in Rerun, in one place, keyed by the world kind that
``world/info`` and ``world/history`` announce (``grid`` and ``arena``).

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
import math
from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.components import LineStrip2DBatch

from bus.run import WorldState
from viewer.qtable import QValues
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
        rec.send_columns(
            "world/agents",
            indexes=indexes,
            columns=rr.Points2D.columns(positions=xy.reshape(-1, 2)).partition([n] * b),
        )
        target = np.array([s.frame["target"] for s in states], dtype=np.float32).reshape(b, 2)
        rec.send_columns(
            "world/target",
            indexes=indexes,
            columns=rr.Points2D.columns(
                positions=np.stack([target[:, 0] - 0.5, self.height - target[:, 1] + 0.5], 1)
            ),
        )
        # grasps change a few times an episode: their labels and the target's colour are
        # logged only on the ticks where they change (latest-at carries them in between)
        changed = []
        for r, row in enumerate(grasp.tolist()):
            if tuple(row) != self._grasps:
                self._grasps = tuple(row)
                changed.append(r)
        if changed:
            rows = grasp[changed].tolist()
            at = [
                rr.TimeColumn("tick", sequence=[states[r].tick for r in changed]),
                rr.TimeColumn("episode", sequence=[states[r].episode for r in changed]),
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


READING_COLORS = ((225, 45, 45), (240, 160, 20), (60, 170, 80))  # l = 0 near, 1 medium, 2 far
ARENA_ACTIONS = ("F", "R", "L", "S")  # forward, turn clockwise (right), counter-clockwise, stand
GOAL_COLOR = (200, 232, 200)
WALL_COLOR = (60, 60, 66)


class ArenaDrawing:
    """The Khepera arena of section 4.2 (:mod:`world.arena`), in millimetres: the room, its
    obstacles and goal region, the robots (discs with their heading), their five rays
    coloured by reading (red near, orange medium, green far), the box, and this episode's
    paths.  Entities as the grid's, plus::

        world/room                walls and obstacles (static outlines)
        world/goal                the goal region (static)
        world/headings            each robot's heading (tick)
        world/rays/<i>            robot i's five rays, to what they hit or 300 mm (tick)
        world/box                 the box's outline, gold once every robot holds it (tick)
        q/<i>/values              max_a Q_i over robot i's own d (rows, near at the top) and
                                  p (columns, 4 straight ahead), the rest of the state as now

    A state vector of the arena says nothing of where a robot is, so approximator queries are
    not drawn on the map (the answers' text shows them).
    """

    kind = "arena"

    def __init__(self, scene: dict, agents: Sequence[int], space: MultiDiscrete) -> None:
        try:
            self.width = float(scene["width"])
            self.height = float(scene["height"])
            self.goal = [float(v) for v in scene["goal"]]
            self.target = [float(v) for v in scene["target"]]
            self.obstacles = [
                [(float(x), float(y)) for x, y in poly] for poly in scene["obstacles"]
            ]
            self.radius = float(scene["robot_radius"])
            self.rays = [float(a) for a in scene["sensor_angles"]]
            self.reach = float(scene["sensor_range"])
            self.local = scene.get("observation") == "local"
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                "an arena scene needs width, height, goal, target, obstacles, robot_radius, "
                f"sensor_angles, sensor_range: {exc!r}"
            ) from None
        if len(self.goal) != 4 or len(self.target) != 4 or len(self.rays) != 5:
            raise ValueError("an arena scene has goal and target [x0, x1, y0, y1] and 5 rays")
        self.agents = list(agents)
        self.space = space
        n = len(self.agents)
        width = 8 + (n - 1) if self.local else 8 * n
        if len(space.low) != width:
            raise ValueError("the arena scene does not match the run's agents and space")
        self._offsets = [0.0] * n  # paths of robots never share a place: no side by side
        self._paths = [np.empty((0, 2), dtype=np.float32) for _ in range(n)]
        self._heads = [0] * n
        self._episode: int | None = None

    # the grid's path logging works on any (x, y) per agent and tick
    _log_paths = GridDrawing._log_paths

    def check(self, state: WorldState) -> None:
        """ValueError unless ``state`` is an arena state of this run: its ``frame`` holds
        ``robots`` [[x, y, heading], ...], ``grasps``, ``box`` [x, y, angle], ``carrying``,
        ``ranges`` and ``readings`` (5 a robot) of every robot, numbers in the room."""
        f = state.frame
        n = len(self.agents)
        if state.world != self.kind:
            raise ValueError(f"a {state.world!r} state in an {self.kind} run")
        robots, grasps, box = f.get("robots"), f.get("grasps"), f.get("box")
        ranges, readings = f.get("ranges"), f.get("readings")
        lists = (robots, grasps, box, ranges, readings)
        if not all(isinstance(v, list) for v in lists) or not isinstance(f.get("carrying"), bool):
            raise ValueError("an arena frame holds robots, grasps, box, carrying, ranges, readings")
        if not (len(robots) == len(grasps) == len(ranges) == len(readings) == n and len(box) == 3):
            raise ValueError("an arena frame needs every robot's pose, grasp, ranges, readings")

        def number(v) -> bool:
            return (v.__class__ is float or v.__class__ is int) and math.isfinite(v)

        slack = 2 * self.radius
        for x, y, *rest in [*robots, box]:
            if not (number(x) and number(y) and len(rest) == 1 and number(rest[0])):
                raise ValueError("poses are [x, y, angle] numbers")
            if not (-slack <= x <= self.width + slack and -slack <= y <= self.height + slack):
                raise ValueError(f"({x}, {y}) is outside the {self.width} x {self.height} room")
        for row, lv in zip(ranges, readings, strict=True):
            ok = isinstance(row, list) and isinstance(lv, list) and len(row) == len(lv) == 5
            if not ok or not all(number(m) for m in row):
                raise ValueError("ranges and readings hold 5 numbers a robot")
            if not all(v.__class__ is int and 0 <= v <= 2 for v in lv):
                raise ValueError(f"readings {lv!r} outside 0..2")
        if not all(g in (0, 1) for g in grasps):
            raise ValueError(f"grasps {grasps!r} are not 0 or 1")

    def _xy(self, x: float, y: float) -> tuple[float, float]:
        return (x, self.height - y)  # Rerun's 2-D views draw y downwards

    def _box_outline(self, x: float, y: float, angle: float) -> list[tuple[float, float]]:
        x0, x1, y0, y1 = self.target
        hw, hh = (x1 - x0) / 2, (y1 - y0) / 2
        c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
        corners = [(-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh), (-hw, -hh)]
        return [self._xy(x + c * u - s * v, y + s * u + c * v) for u, v in corners]

    def log_static(self, rec: rr.RecordingStream) -> None:
        w, h = self.width, self.height
        walls = [[(0, 0), (w, 0), (w, h), (0, h), (0, 0)]]
        walls += [[self._xy(*p) for p in [*poly, poly[0]]] for poly in self.obstacles]
        room = rr.LineStrips2D(walls, colors=WALL_COLOR, radii=8.0, draw_order=5.0)
        rec.log("world/room", room, static=True)
        gx0, gx1, gy0, gy1 = self.goal
        goal = rr.Boxes2D(
            mins=[self._xy(gx0, gy1)],
            sizes=[(gx1 - gx0, gy1 - gy0)],
            colors=GOAL_COLOR,
            labels="goal",
            draw_order=1.0,
        )
        rec.log("world/goal", goal, static=True)
        colors = [agent_color(i) for i in self.agents]
        robots = rr.Points2D.from_fields(colors=colors, radii=self.radius, draw_order=40.0)
        rec.log("world/agents", robots, static=True)
        arrows = rr.Arrows2D.from_fields(colors=(250, 250, 250), radii=6.0, draw_order=41.0)
        rec.log("world/headings", arrows, static=True)
        for i in self.agents:
            style = rr.LineStrips2D.from_fields(colors=agent_color(i), radii=10.0, draw_order=20.0)
            rec.log(f"world/paths/{i}", style, static=True)
            rec.log(f"world/paths/{i}/recent", style, static=True)
            series = rr.SeriesLines(colors=agent_color(i), names=f"agent {i}")
            rec.log(f"reward/{i}", series, static=True)
            rec.set_time("tick", sequence=0)
            rec.set_time("episode", sequence=0)
            blank = np.empty((9, 9, 3), dtype=np.uint8)
            blank[:] = UNVISITED_CELL
            rec.log(f"q/{i}/values", rr.Image(blank, magnification_filter="Nearest"))
            rec.reset_time()

    def log_ticks(self, rec: rr.RecordingStream, states: Sequence[WorldState]) -> None:
        """Robots, headings, rays, box, paths and rewards of consecutive states, as columns."""
        if not states:
            return
        n, b = len(self.agents), len(states)
        poses = np.array([s.frame["robots"] for s in states], dtype=np.float64).reshape(b, n, 3)
        xy = np.empty((b, n, 2), dtype=np.float32)
        xy[..., 0] = poses[..., 0]
        xy[..., 1] = self.height - poses[..., 1]
        indexes = [
            rr.TimeColumn("tick", sequence=[s.tick for s in states]),
            rr.TimeColumn("episode", sequence=[s.episode for s in states]),
        ]
        grasps = [g for s in states for g in s.frame["grasps"]]
        labels = [
            f"{i} {'holds' if g else 'free'}" for i, g in zip(self.agents * b, grasps, strict=True)
        ]
        points = rr.Points2D.columns(positions=xy.reshape(-1, 2), labels=labels)
        rec.send_columns("world/agents", indexes=indexes, columns=points.partition([n] * b))
        th = np.radians(poses[..., 2])
        vec = np.stack([np.cos(th), -np.sin(th)], -1) * self.radius
        arrows = rr.Arrows2D.columns(origins=xy.reshape(-1, 2), vectors=vec.reshape(-1, 2))
        rec.send_columns("world/headings", indexes=indexes, columns=arrows.partition([n] * b))
        for k, i in enumerate(self.agents):
            strips, colors = [], []
            for s, row in zip(states, poses[:, k, :], strict=True):
                x, y, h = row
                seen = zip(self.rays, s.frame["ranges"][k], s.frame["readings"][k], strict=True)
                for a, mm, lv in seen:
                    d = self.reach if mm < 0 else mm
                    c, sn = math.cos(math.radians(h + a)), math.sin(math.radians(h + a))
                    p0 = self._xy(x + self.radius * c, y + self.radius * sn)
                    p1 = self._xy(x + (self.radius + d) * c, y + (self.radius + d) * sn)
                    strips.append([p0, p1])
                    colors.append(READING_COLORS[lv])
            rays = rr.LineStrips2D.columns(strips=strips, colors=colors, radii=[4.0] * len(strips))
            rec.send_columns(f"world/rays/{i}", indexes=indexes, columns=rays.partition([5] * b))
        outlines = [self._box_outline(*s.frame["box"]) for s in states]
        carried = [bool(s.frame["carrying"]) for s in states]
        box = rr.LineStrips2D.columns(
            strips=outlines,
            colors=[CARRIED_COLOR if c else TARGET_COLOR for c in carried],
            radii=[8.0] * b,
            labels=["carried" if c else "box" for c in carried],
        )
        rec.send_columns("world/box", indexes=indexes, columns=box)
        self._log_paths(rec, indexes, states, xy)
        rewards = np.array([s.rewards for s in states], dtype=np.float64).reshape(b, -1)
        for k, i in enumerate(self.agents):
            if k < rewards.shape[1]:
                scalars = rr.Scalars.columns(scalars=rewards[:, k])
                rec.send_columns(f"reward/{i}", indexes=indexes, columns=scalars)

    # -- value maps: max Q over the robot's own d (rows) and p (columns) -----------------------
    def _own(self, agent: int, state: WorldState | None) -> tuple[list[int], int]:
        """Robot ``agent``'s observation now (all zeros before any state, d and p far and
        behind) and where its d sits in it."""
        k = self.agents.index(agent)
        if state is None:
            obs = [2] * 5 + [8, 0, 0]
            obs = obs * len(self.agents) if not self.local else obs + [0] * (len(self.agents) - 1)
        elif self.local:
            joint = list(state.observation)
            flags = [joint[8 * m + 7] for m in range(len(self.agents)) if m != k]
            obs = joint[8 * k : 8 * k + 8] + flags
        else:
            obs = list(state.observation)
        return obs, (5 if self.local else 8 * k + 5)

    def value_map(self, agent: int, learner: QValues, state: WorldState | None):
        """(image 9 x 9, cell centres, greedy actions): max_a Q over robot ``agent``'s own
        d (rows, 0 on top) and p (columns), the rest of its observation as in ``state``."""
        obs, at = self._own(agent, state)
        img = np.empty((9, 9, 3), dtype=np.uint8)
        img[:] = UNVISITED_CELL
        cells, values, actions = [], [], []
        for d in range(9):
            for p in range(9):
                o = list(obs)
                o[at], o[at + 1] = d, p
                try:
                    s = self.space.index(o)
                except ValueError:
                    continue
                if learner.has_state(s):
                    cells.append((p, d))
                    values.append(float(np.max(learner.q_values(s))))
                    actions.append(learner.greedy_action(s))
        if values:
            import matplotlib

            lo, hi = min(values), max(values)
            span = hi - lo if hi > lo else 1.0
            cmap = matplotlib.colormaps["viridis"]
            for (p, d), v in zip(cells, values, strict=True):
                img[d, p] = [round(255 * c) for c in cmap(((v - lo) / span) ** 0.5)[:3]]
        return img, [(p + 0.5, d + 0.5) for p, d in cells], actions, values

    def value_context(self, agent: int, state: WorldState | None) -> tuple:
        if state is None:
            return ()
        obs, at = self._own(agent, state)
        return tuple(obs[:at] + obs[at + 2 :])

    def log_values(self, rec, agent: int, learner: QValues, state: WorldState | None) -> int:
        img, centres, actions, values = self.value_map(agent, learner, state)
        rec.log(f"q/{agent}/values", rr.Image(img, magnification_filter="Nearest", draw_order=0.0))
        if centres:
            labels = [
                f"{ARENA_ACTIONS[a] if 0 <= a < 4 else a} {v:.2f}"
                for a, v in zip(actions, values, strict=True)
            ]
            policy = rr.Points2D(
                centres, radii=0.05, labels=labels, colors=(250, 250, 250), draw_order=35.0
            )
            rec.log(f"q/{agent}/policy", policy)
        else:
            rec.log(f"q/{agent}/policy", rr.Clear(recursive=False))
        return len(centres)

    def log_queries(self, rec: rr.RecordingStream, method: str, states) -> None:
        """Nothing on the map: an arena state vector has no position (see the class doc)."""

    def world_view(self) -> rrb.Spatial2DView:
        return rrb.Spatial2DView(
            origin="world",
            name="Arena: robots, rays, box, paths this episode",
            visual_bounds=rrb.VisualBounds2D(x_range=[0, self.width], y_range=[0, self.height]),
        )

    def value_views(self) -> list[rrb.Spatial2DView]:
        return [
            rrb.Spatial2DView(
                origin=f"q/{i}",
                name=f"Robot {i}: max Q over its d (rows) and p (columns), the rest as now",
                visual_bounds=rrb.VisualBounds2D(x_range=[0, 9], y_range=[0, 9]),
            )
            for i in self.agents
        ]


DRAWINGS: dict[str, type] = {"grid": GridDrawing, "arena": ArenaDrawing}
"""World kind -> drawing class.  A new world registers its drawing here."""


def drawing_for(kind: str, scene: dict, agents: Sequence[int], space: MultiDiscrete):
    """The drawing of a world kind; ValueError naming the known kinds for any other."""
    cls = DRAWINGS.get(kind)
    if cls is None:
        raise ValueError(f"no drawing for world kind {kind!r}; known: {sorted(DRAWINGS)}")
    return cls(scene, agents, space)
