"""The arena's drawing (section 4.2) in Rerun."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from bus.run import StateColumns, WorldState
from viewer.qtable import QValues
from viewer.worlds.common import (
    CARRIED_COLOR,
    TARGET_COLOR,
    UNVISITED_CELL,
    Drawing,
    agent_color,
    value_colors,
)
from world.spaces import MultiDiscrete

READING_COLORS = ((225, 45, 45), (240, 160, 20), (60, 170, 80))  # l = 0 near, 1 medium, 2 far
ARENA_ACTIONS = ("F", "R", "L", "S")  # forward, turn clockwise (right), counter-clockwise, stand
GOAL_COLOR = (200, 232, 200)
WALL_COLOR = (60, 60, 66)


class ArenaDrawing(Drawing):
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

    def check(self, state: WorldState) -> None:
        """ValueError unless ``state`` is an arena state of this run: its ``frame`` holds
        ``robots`` [[x, y, heading], ...], ``grasps``, ``box`` [x, y, angle], ``carrying``,
        ``ranges`` and ``readings`` (5 a robot) of every robot, numbers in the room."""
        if state.world != self.kind:
            raise ValueError(f"a {state.world!r} state in an {self.kind} run")
        self._check_frame(state.frame)

    def frame_arrays(self, cols: StateColumns) -> dict[str, np.ndarray]:
        """ValueError unless every row of ``cols`` passes :meth:`check`; the robots' poses
        (rows, robots, 3) as an array."""
        if cols.world != self.kind:
            raise ValueError(f"a {cols.world!r} state in an {self.kind} run")
        for f in cols.frames:
            self._check_frame(f)
        n, b = len(self.agents), len(cols)
        poses = np.array([f["robots"] for f in cols.frames], dtype=np.float64).reshape(b, n, 3)
        return {"poses": poses}

    def _check_frame(self, f: dict) -> None:
        n = len(self.agents)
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

    def log_ticks(
        self, rec: rr.RecordingStream, cols: StateColumns, arrays: dict | None = None
    ) -> None:
        """Robots, headings, rays, box, paths and rewards of consecutive states, as columns
        (``arrays``: their :meth:`frame_arrays`, if already read)."""
        if not len(cols):
            return
        arrays = arrays if arrays is not None else self.frame_arrays(cols)
        n, b, frames = len(self.agents), len(cols), cols.frames
        poses = arrays["poses"]
        xy = np.empty((b, n, 2), dtype=np.float32)
        xy[..., 0] = poses[..., 0]
        xy[..., 1] = self.height - poses[..., 1]
        indexes = [
            rr.TimeColumn("tick", sequence=cols.tick),
            rr.TimeColumn("episode", sequence=cols.episode),
        ]
        grasps = [g for f in frames for g in f["grasps"]]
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
            for f, row in zip(frames, poses[:, k, :], strict=True):
                x, y, h = row
                seen = zip(self.rays, f["ranges"][k], f["readings"][k], strict=True)
                for a, mm, lv in seen:
                    d = self.reach if mm < 0 else mm
                    c, sn = math.cos(math.radians(h + a)), math.sin(math.radians(h + a))
                    p0 = self._xy(x + self.radius * c, y + self.radius * sn)
                    p1 = self._xy(x + (self.radius + d) * c, y + (self.radius + d) * sn)
                    strips.append([p0, p1])
                    colors.append(READING_COLORS[lv])
            rays = rr.LineStrips2D.columns(strips=strips, colors=colors, radii=[4.0] * len(strips))
            rec.send_columns(f"world/rays/{i}", indexes=indexes, columns=rays.partition([5] * b))
        outlines = [self._box_outline(*f["box"]) for f in frames]
        carried = [bool(f["carrying"]) for f in frames]
        box = rr.LineStrips2D.columns(
            strips=outlines,
            colors=[CARRIED_COLOR if c else TARGET_COLOR for c in carried],
            radii=[8.0] * b,
            labels=["carried" if c else "box" for c in carried],
        )
        rec.send_columns("world/box", indexes=indexes, columns=box)
        self._log_paths(rec, indexes, cols, xy)
        rewards = cols.rewards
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
            where = np.array(cells, dtype=np.int64)
            img[where[:, 1], where[:, 0]] = value_colors(values)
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
