"""The Khepera arena of the paper's section 4.2 (Tables 2-4, eq. 25), in 2-D physics (pymunk).

Two (or more) Khepera-like robots in a room they know nothing about must find a box, grasp
it together and push it into the goal region.  Units are millimetres, seconds and degrees;
x runs right, y up, the origin is the room's bottom-left corner.  Rules, as implemented here:

* **Room** (a layout file, :func:`load_arena`): 1,800 mm wide and 3,000 mm long, so that every
  coordinate of Table 2 fits; static walls and obstacles (convex polygons).  The robots are
  never told where anything is; they only sense it.
* **Robots**: discs of :data:`ROBOT_DIAMETER` = 130 mm, the Khepera III, the model with five
  ultrasonic sensors (Figure 9).  Differential drive: each robot is a dynamic body dragged by
  a kinematic control body through a pivot joint and a gear joint (the "tank" pattern: setting
  a dynamic body's velocity directly leaves it sunk into what it pushes).
* **Actions** (section 4.2): 0 forward 50 mm, 1 turn 25 degrees clockwise, 2 turn 25 degrees
  counter-clockwise, 3 stand still.  Each is carried out over ``substeps`` physics steps of
  :data:`DT` seconds (default 5 x 40 ms: 250 mm/s, 125 deg/s), after which every body is at
  rest again.
* **Sensing, eq. 25**: robot a's state is [l_a1..l_a5, d_a, p_a, g_a].  The five range
  sensors are ray casts from the robot's rim at :data:`SENSOR_ANGLES` = +90, +45, 0, -45, -90
  degrees from its heading (left to right); they see walls, obstacles and other robots (the
  paper's "obstacles or agents", not the box), and read 0 near (< 100 mm), 1 medium
  (< 300 mm), 2 far.  d_a in 0..8 bins the gap between the robot's rim and the box (once the
  robot grasps: the distance from the box's centre to the goal region) at
  :data:`DISTANCE_EDGES`; p_a in 0..8 bins the signed bearing from the robot's heading to the
  box's centre (once it grasps: to the goal's centre) in 40-degree bins, 4 straight ahead
  (-20..20), 0 and 8 behind.  g_a is 1 while grasping.  The joint state is every robot's 8
  values in agent order (16 for two robots, about 1.5e9 values); with ``observation =
  "local"`` each robot observes its own 8 values and its teammates' grasp flags only.
  ``sensor_noise`` (mm) and ``bearing_noise`` (degrees) add Gaussian noise before binning.
* **Grasp and carry**: a robot touching the box grasps it (reward 1) and is welded to it;
  a holding robot's actions do nothing until every robot holds.  Then the box moves with its
  holders.  The box's centre inside the goal region delivers: reward 10 to every robot, the
  episode terminates.
* **Collisions**: a robot touching a wall, an obstacle or another robot, or the carried box
  touching a wall or an obstacle, ends the episode at once (outcome ``collision``, a terminal
  state; reward ``collision_reward``, 0 in the paper).  Episodes are truncated after
  ``max_steps`` (2,000, section 4.2).
* **Starts**: ``starts = "random"`` (section 4.2: "the start points are randomly selected"):
  uniform free poses at least four moves from any collision (rims 210 mm from walls,
  obstacles and the box, 410 mm from each other; 110 mm with more than four robots),
  headings uniform; ``start_clearance`` (ours, default 210 mm) changes the rims' distance
  from walls, obstacles and the box (Table 2's poses are 47-50 mm from a wall);
  ``"tests"`` cycles through Table 2's three tests; ``"test1"`` etc. is one of them;
  ``"mix"`` (ours) draws, per episode, one of Table 2's tests with probability
  ``tests_share`` (default 0.25) and a random start otherwise, from the episode's generator.
* **Shaping potential** (ours, not the paper's; :mod:`world.shaping`): :meth:`Arena.potentials`
  gives each robot's Phi from the true (noise-free) distances d bins; the world's rewards
  stay the paper's, the training schedule shapes them (:class:`world.episodes.Lockstep`).

Deterministic: the physics space is built afresh at every reset and stepped single-threaded,
and all randomness comes from a generator seeded from (seed, episode), so the same seed,
episode and actions give bit-identical states in any process.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymunk
from pymunk._chipmunk import ffi, lib

from world import arena_sets
from world.base import DELIVERED, STEP_LIMIT, Observation, Start, StepResult, World
from world.layout_files import builtin_names, read_layout_toml
from world.shaping import arena_potential
from world.spaces import MultiDiscrete

FORWARD, TURN_CW, TURN_CCW, STAND = range(4)
ACTION_NAMES = ("forward", "turn-cw", "turn-ccw", "stand")
N_ACTIONS = 4
FORWARD_MM = 50.0
TURN_DEG = 25.0

ROBOT_DIAMETER = 130.0  # Khepera III (five ultrasonic sensors, Figure 9)
ROBOT_RADIUS = ROBOT_DIAMETER / 2
ROBOT_MASS = 0.69  # kg, Khepera III
BOX_MASS = 2.0  # kg
SENSOR_ANGLES = (90.0, 45.0, 0.0, -45.0, -90.0)  # degrees from the heading, left to right
NEAR_MM, FAR_MM = 100.0, 300.0  # range readings: 0 below NEAR, 1 below FAR, 2 beyond
DISTANCE_EDGES = (50.0, 100.0, 200.0, 350.0, 500.0, 750.0, 1000.0, 1500.0)  # d bins, mm
BEARING_BIN_DEG = 40.0  # p bins: nine of 40 degrees, 4 straight ahead
# random starts: rims this far from walls, obstacles and the box, and from each other, so that
# no start is within four moves (50 mm each, robots closing at 100 mm a step) of a collision
START_CLEARANCE = 210.0
START_SEPARATION = 410.0
DT = 0.04  # seconds per physics step
SUBSTEPS = 5  # physics steps per action

GRASP_REWARD = 1.0
DELIVERY_REWARD = 10.0
COLLISION = "collision"
MAX_AGENTS = 8
OBSERVATIONS = ("joint", "local")
START_MODES = ("random", "tests", "mix")  # and every named start of the layout
MIX_TESTS_SHARE = 0.25  # starts = "mix": the default share of episodes from the tests

# collision types, and shape-filter categories for the range sensors
_ROBOT, _WALL, _OBSTACLE, _BOX = 1, 2, 3, 4
_CAT_WALL, _CAT_OBSTACLE, _CAT_ROBOT, _CAT_BOX = 1, 2, 4, 8
_SENSED = _CAT_WALL | _CAT_OBSTACLE | _CAT_ROBOT
_BIG = 1e9  # joint force/torque bounds: the control bodies are obeyed exactly
_WALL_THICKNESS = 200.0
_ZERO_VECT = ffi.new("cpVect *")  # (0, 0), a C struct: cffi converts a tuple on every call
_ZERO = _ZERO_VECT[0]
_new = tuple.__new__  # builds a named tuple without its argument parsing (every step)

Rect = tuple[float, float, float, float]  # x0, x1, y0, y1


@dataclass(frozen=True)
class ArenaLayout:
    """A room: size, the box's footprint, the goal region, obstacles, named start sets."""

    name: str
    target: Rect
    goal: Rect
    obstacles: tuple[tuple[tuple[float, float], ...], ...] = ()
    starts: dict[str, Start] = field(default_factory=dict)
    width: float = 1800.0
    height: float = 3000.0

    def __post_init__(self) -> None:
        w, h = self.width, self.height
        if not (500 <= w <= 100_000 and 500 <= h <= 100_000):
            raise ValueError(f"arena {self.name!r}: size {w} x {h} mm outside 500..100,000")
        for what, (x0, x1, y0, y1) in (("target", self.target), ("goal", self.goal)):
            if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
                raise ValueError(f"arena {self.name!r}: {what} {[x0, x1, y0, y1]} not in the room")
        for k, poly in enumerate(self.obstacles):
            if len(poly) < 3:
                raise ValueError(f"arena {self.name!r}: obstacles[{k}] needs at least 3 points")
            for x, y in poly:
                if not (0 <= x <= w and 0 <= y <= h):
                    raise ValueError(f"arena {self.name!r}: obstacles[{k}] point {[x, y]} outside")
        for name, start in self.starts.items():
            for pose in start:
                if len(pose) != 3 or not (0 < pose[0] < w and 0 < pose[1] < h):
                    raise ValueError(
                        f"arena {self.name!r}: starts.{name} pose {list(pose)} is not "
                        "[x, y, heading] inside the room"
                    )

    @property
    def target_centre(self) -> tuple[float, float]:
        x0, x1, y0, y1 = self.target
        return (x0 + x1) / 2, (y0 + y1) / 2

    @property
    def goal_centre(self) -> tuple[float, float]:
        x0, x1, y0, y1 = self.goal
        return (x0 + x1) / 2, (y0 + y1) / 2

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "target": list(self.target),
            "goal": list(self.goal),
            "obstacles": [[list(p) for p in poly] for poly in self.obstacles],
            "starts": {k: [list(p) for p in v] for k, v in self.starts.items()},
        }

    @classmethod
    def from_dict(cls, d: dict) -> ArenaLayout:
        try:
            return cls(
                name=str(d.get("name", "custom")),
                width=float(d.get("width", 1800.0)),
                height=float(d.get("height", 3000.0)),
                target=_rect(d["target"], "target"),
                goal=_rect(d["goal"], "goal"),
                obstacles=tuple(
                    tuple((float(p[0]), float(p[1])) for p in poly)
                    for poly in d.get("obstacles", [])
                ),
                starts={
                    str(k): tuple(tuple(float(c) for c in pose) for pose in v)
                    for k, v in d.get("starts", {}).items()
                },
            )
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"malformed arena layout: {exc!r}") from exc


def _rect(v: Sequence[float], what: str) -> Rect:
    if len(v) != 4:
        raise ValueError(f"{what} is [x0, x1, y0, y1], got {v!r}")
    x0, x1, y0, y1 = (float(c) for c in v)
    return x0, x1, y0, y1


def builtin_arenas() -> list[str]:
    return builtin_names("arenas")


def load_arena(name_or_path: str | Path) -> ArenaLayout:
    """A built-in arena by name (``paper``) or an arena TOML file by path."""
    return ArenaLayout.from_dict(read_layout_toml(name_or_path, "arenas", "arena layout"))


def distance_bin(mm: float) -> int:
    """d of eq. 25: 0 below 50 mm ... 8 from 1,500 mm (:data:`DISTANCE_EDGES`)."""
    return bisect.bisect_right(DISTANCE_EDGES, mm)


def bearing_bin(deg: float) -> int:
    """p of eq. 25 for a signed bearing in degrees (left positive): 4 for -20..20."""
    b = int(((deg + 180.0) % 360.0) // BEARING_BIN_DEG)
    return 8 if b > 8 else b


def range_reading(mm: float) -> int:
    """l of eq. 25: 0 near (< 100 mm), 1 medium (< 300 mm), 2 far."""
    return 0 if mm < NEAR_MM else (1 if mm < FAR_MM else 2)


class _Queries:
    """The queries :meth:`Arena._sense` makes every step, through chipmunk's C functions with
    result structs allocated once: pymunk's public ``segment_query_first``, ``point_query``
    and ``Body.position`` build a result object (and look the shape up) on every call,
    which costs as much as the query itself.  Same functions, same numbers (a test compares
    them with the public API).  Also the C handles of one built space that every step uses:
    ``robots``, ``controls`` and ``box`` (bodies), ``box_shape``, ``filters`` (each robot's
    sensor filter as a C struct: cffi converts a Python tuple on every call)."""

    def __init__(
        self,
        space: pymunk.Space,
        box: pymunk.Body | None = None,
        box_shape: pymunk.Shape | None = None,
        robots: Sequence[pymunk.Body] = (),
        controls: Sequence[pymunk.Body] = (),
        filters: Sequence[pymunk.ShapeFilter] = (),
    ) -> None:
        self._space = space._space
        self._ray = ffi.new("cpSegmentQueryInfo *")
        self._point = ffi.new("cpPointQueryInfo *")
        self.box = None if box is None else box._body
        self.box_shape = None if box_shape is None else box_shape._shape
        self.robots = tuple(b._body for b in robots)
        self.controls = tuple(b._body for b in controls)
        self.bodies = (*self.robots, self.box)  # what comes to rest after every action
        self._filter_structs = [ffi.new("cpShapeFilter *", tuple(f)) for f in filters]
        self.filters = tuple(f[0] for f in self._filter_structs)  # kept alive by the above

    def ray(self, start, end, shape_filter) -> float | None:
        """``alpha`` (0..1 along the segment) of the first shape hit, or None."""
        info = self._ray
        if lib.cpSpaceSegmentQueryFirst(self._space, start, end, 0.0, shape_filter, info):
            return info.alpha
        return None

    def gap(self, shape: pymunk.Shape, x: float, y: float) -> float:
        """Signed distance from (x, y) to ``shape``'s surface (negative inside)."""
        return lib.cpShapePointQuery(shape._shape, (x, y), self._point)

    @staticmethod
    def position(body: pymunk.Body) -> tuple[float, float]:
        p = lib.cpBodyGetPosition(body._body)
        return p.x, p.y

    @staticmethod
    def angle(body: pymunk.Body) -> float:
        return lib.cpBodyGetAngle(body._body)

    @staticmethod
    def drive(body: pymunk.Body, v: tuple[float, float], w: float) -> None:
        """``body.velocity = v; body.angular_velocity = w`` (pymunk's setters check types
        in a Python ``__setattr__`` on every call)."""
        lib.cpBodySetVelocity(body._body, v)
        lib.cpBodySetAngularVelocity(body._body, w)


class Arena(World):
    """The arena task as a simultaneous-move environment (see the module docstring)."""

    kind = "arena"
    n_actions = N_ACTIONS
    action_names = ACTION_NAMES

    def __init__(
        self,
        layout: ArenaLayout,
        n_agents: int = 2,
        max_steps: int = 2000,
        *,
        observation: str = "joint",
        starts: str = "random",
        sensor_noise: float = 0.0,
        bearing_noise: float = 0.0,
        substeps: int = SUBSTEPS,
        collision_reward: float = 0.0,
        start_clearance: float = START_CLEARANCE,
        tests_share: float = MIX_TESTS_SHARE,
        seed: int = 0,
    ) -> None:
        if not 1 <= n_agents <= MAX_AGENTS:
            raise ValueError(f"n_agents must be in 1..{MAX_AGENTS}, got {n_agents}")
        if max_steps < 1:
            raise ValueError("max_steps must be >= 1")
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
        tests = [k for k, v in layout.starts.items() if len(v) == n_agents]
        if starts not in (*START_MODES, *tests):
            raise ValueError(
                f"starts must be 'random', 'tests', 'mix' or one of {tests} (arena "
                f"{layout.name!r}, {n_agents} agents), got {starts!r}"
            )
        if starts in ("tests", "mix") and not tests:
            raise ValueError(f"arena {layout.name!r} has no start sets for {n_agents} agents")
        if not 1 <= substeps <= 100:
            raise ValueError(f"substeps must be in 1..100, got {substeps}")
        if sensor_noise < 0 or bearing_noise < 0:
            raise ValueError("sensor_noise and bearing_noise must be >= 0")
        if not 0.0 <= start_clearance <= 1000.0:
            raise ValueError(f"start_clearance must be in 0..1000 mm, got {start_clearance}")
        if not 0.0 <= tests_share <= 1.0:
            raise ValueError(f"tests_share must be in 0..1, got {tests_share}")
        self.layout = layout
        self.n_agents = n_agents
        self.max_steps = max_steps
        self.observation_mode = observation
        self.starts_mode = starts
        self.sensor_noise = float(sensor_noise)
        self.bearing_noise = float(bearing_noise)
        self.substeps = substeps
        self.collision_reward = float(collision_reward)
        self.start_clearance = float(start_clearance)
        self.tests_share = float(tests_share)
        self._tests = tuple(layout.starts[k] for k in tests)
        self._test_names = tuple(tests)
        per = (2,) * len(SENSOR_ANGLES) + (8, 8, 1)
        self.state_space = MultiDiscrete((0,) * (8 * n_agents), per * n_agents)
        if observation == "joint":
            self.observation_space = self.state_space
        else:
            self.observation_space = MultiDiscrete(
                (0,) * (8 + n_agents - 1), per + (1,) * (n_agents - 1)
            )
        # motion per physics step
        self._speed = FORWARD_MM / (substeps * DT)
        self._omega = math.radians(TURN_DEG) / (substeps * DT)
        self._rays = tuple(math.radians(a) for a in SENSOR_ANGLES)
        self._goal_centre = layout.goal_centre
        self._filters = tuple(
            pymunk.ShapeFilter(group=i + 1, categories=_CAT_ROBOT, mask=_SENSED)
            for i in range(n_agents)
        )
        self._seed = int(seed)
        self._rng = np.random.default_rng(self._seed)
        self._cycle = 0
        self._eval_starts: dict[str, tuple[Start, ...]] | None = None
        self._t = 0
        self._done = True
        self._outcome: str | None = None
        self._joint: Observation = ()
        self._obs: tuple[Observation, ...] = ()
        self._ranges: list[list[float]] = []
        self._dists: list[float] = []  # per robot: the true distance d bins (no noise)
        self._starts_space = self._static_space()
        self._build()

    # -- physics ------------------------------------------------------------------------------
    def _static_space(self) -> pymunk.Space:
        """Walls, obstacles and the box where it starts, as static shapes: where starts are
        checked for room."""
        space = pymunk.Space()
        self._add_room(space)
        x0, x1, y0, y1 = self.layout.target
        box = pymunk.Poly(space.static_body, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
        box.filter = pymunk.ShapeFilter(categories=_CAT_BOX)
        space.add(box)
        return space

    def _add_room(self, space: pymunk.Space) -> None:
        lay = self.layout
        w, h, t = lay.width, lay.height, _WALL_THICKNESS
        wall_filter = pymunk.ShapeFilter(categories=_CAT_WALL)
        for x0, x1, y0, y1 in ((-t, 0, -t, h + t), (w, w + t, -t, h + t),
                               (0, w, -t, 0), (0, w, h, h + t)):  # fmt: skip
            s = pymunk.Poly(space.static_body, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
            s.collision_type, s.filter = _WALL, wall_filter
            space.add(s)
        obstacle_filter = pymunk.ShapeFilter(categories=_CAT_OBSTACLE)
        for poly in lay.obstacles:
            s = pymunk.Poly(space.static_body, poly)
            s.collision_type, s.filter = _OBSTACLE, obstacle_filter
            space.add(s)

    def _build(self) -> None:
        """A fresh space: walls, obstacles, the box, the robots (placed by :meth:`_place`)."""
        lay = self.layout
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        self._add_room(space)
        x0, x1, y0, y1 = lay.target
        bw, bh = x1 - x0, y1 - y0
        box = pymunk.Body(BOX_MASS, pymunk.moment_for_box(BOX_MASS, (bw, bh)))
        box.position = lay.target_centre
        box_shape = pymunk.Poly.create_box(box, (bw, bh))
        box_shape.collision_type = _BOX
        box_shape.filter = pymunk.ShapeFilter(categories=_CAT_BOX)
        space.add(box, box_shape)
        robots, controls, shapes = [], [], {}
        moment = pymunk.moment_for_circle(ROBOT_MASS, 0, ROBOT_RADIUS)
        for i in range(self.n_agents):
            body = pymunk.Body(ROBOT_MASS, moment)
            shape = pymunk.Circle(body, ROBOT_RADIUS)
            shape.collision_type = _ROBOT
            shape.filter = pymunk.ShapeFilter(group=i + 1, categories=_CAT_ROBOT)
            control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            pivot = pymunk.PivotJoint(control, body, (0, 0), (0, 0))
            gear = pymunk.GearJoint(control, body, 0.0, 1.0)
            for j in (pivot, gear):
                j.max_bias, j.max_force = 0.0, _BIG
            space.add(body, shape, control, pivot, gear)
            robots.append(body)
            controls.append(control)
            shapes[shape] = i
        space.on_collision(_ROBOT, _WALL, begin=self._on_crash)
        space.on_collision(_ROBOT, _OBSTACLE, begin=self._on_crash)
        space.on_collision(_ROBOT, _ROBOT, begin=self._on_crash)
        space.on_collision(_ROBOT, _BOX, begin=self._on_touch_box)
        space.on_collision(_BOX, _WALL, begin=self._on_box_crash)
        space.on_collision(_BOX, _OBSTACLE, begin=self._on_box_crash)
        self._space, self._box, self._box_shape = space, box, box_shape
        self._fast = _Queries(space, box, box_shape, robots, controls, self._filters)
        self._robots, self._controls, self._robot_of = robots, controls, shapes
        self._added = True  # the next physics step is pymunk's own (see step)
        self._held = [False] * self.n_agents
        self._carrying = False
        self._crashed = False
        self._touched: list[int] = []

    def _on_crash(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        self._crashed = True

    def _on_box_crash(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        if self._carrying:
            self._crashed = True

    def _on_touch_box(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        robot = arbiter.shapes[0] if arbiter.shapes[0] in self._robot_of else arbiter.shapes[1]
        i = self._robot_of[robot]
        if not self._held[i] and i not in self._touched:
            self._touched.append(i)  # welded after the physics step (the space is locked now)

    def _grasp(self, i: int) -> None:
        """Weld robot ``i`` to the box where it touches it."""
        body, box = self._robots[i], self._box
        pivot = pymunk.PivotJoint(body, box, body.position)
        gear = pymunk.GearJoint(body, box, box.angle - body.angle, 1.0)
        for j in (pivot, gear):
            j.collide_bodies = False
        self._space.add(pivot, gear)
        self._added = True
        self._held[i] = True

    def _place(self, start: Start) -> None:
        if len(start) != self.n_agents:
            raise ValueError(f"a start needs {self.n_agents} poses, got {len(start)}")
        for body, control, pose in zip(self._robots, self._controls, start, strict=True):
            x, y = float(pose[0]), float(pose[1])
            heading = math.radians(float(pose[2])) if len(pose) > 2 else math.pi / 2
            body.position = control.position = (x, y)
            body.angle = control.angle = heading
        self._space.reindex_shapes_for_body(self._box)
        for body in self._robots:
            self._space.reindex_shapes_for_body(body)
        for shape in self._robot_of:
            clear = self._space.point_query_nearest(
                shape.body.position, ROBOT_RADIUS, pymunk.ShapeFilter(group=shape.filter.group)
            )
            if clear is not None:
                raise ValueError(f"start {[list(p) for p in start]}: a robot overlaps something")

    # -- episode ----------------------------------------------------------------------------
    def seed(self, seed: int | None) -> None:
        self._seed = 0 if seed is None else int(seed)
        self._rng = np.random.default_rng(seed)
        self._cycle = 0

    def reset(self, start: Start | None = None, *, episode: int | None = None) -> Observation:
        """Start from ``start`` (poses [x, y, heading]; None: as ``starts`` says); with
        ``episode``, the episode's generator is seeded from (seed, episode)."""
        if episode is not None:
            self._rng = np.random.default_rng([self._seed, int(episode)])
        if start is None:
            mode = self.starts_mode
            if mode == "mix":  # one draw decides, then the same generator places the robots
                u = float(self._rng.random())
                if u < self.tests_share:
                    start = self._tests[int(self._rng.integers(len(self._tests)))]
                else:
                    start = self.random_start(self._rng, self.start_clearance)
            elif mode == "random":
                start = self.random_start(self._rng, self.start_clearance)
            elif mode == "tests":
                k = episode if episode is not None else self._cycle
                self._cycle = k + 1
                start = self._tests[k % len(self._tests)]
            else:
                start = self.layout.starts[self.starts_mode]
        self._build()
        self._place(start)
        self._t = 0
        self._done = False
        self._outcome = None
        self._sense()
        return self._joint

    def random_start(self, rng: np.random.Generator, clearance: float = START_CLEARANCE) -> Start:
        """Uniform poses whose rims lie ``clearance`` (default :data:`START_CLEARANCE`, four
        moves) from walls, obstacles and the box and :data:`START_SEPARATION` from each
        other (110 mm with more than four robots, which do not fit otherwise); headings
        uniform."""
        lay, r, c = self.layout, ROBOT_RADIUS, clearance
        apart = 2 * r + (START_SEPARATION if self.n_agents <= 4 else 110.0)
        sensed = pymunk.ShapeFilter(mask=_CAT_WALL | _CAT_OBSTACLE | _CAT_BOX)
        for _ in range(1000):
            poses: list[tuple[float, float, float]] = []
            for _ in range(200 * self.n_agents):  # then start over: earlier poses may block
                x = float(rng.uniform(r + c, lay.width - r - c))
                y = float(rng.uniform(r + c, lay.height - r - c))
                heading = float(rng.uniform(0.0, 360.0))
                if self._starts_space.point_query_nearest((x, y), r + c, sensed) is not None:
                    continue
                if any(math.hypot(x - px, y - py) < apart for px, py, _ in poses):
                    continue
                poses.append((x, y, heading))
                if len(poses) == self.n_agents:
                    return tuple(poses)
        raise RuntimeError(f"arena {lay.name!r}: no room for {self.n_agents} robots")

    def observations(self) -> tuple[Observation, ...]:
        return self._obs

    def step(self, actions: Sequence[int]) -> StepResult:
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        n = self.n_agents
        if len(actions) != n:
            raise ValueError(f"expected {n} actions, got {len(actions)}")
        for a in actions:
            if a.__class__ is not int or not 0 <= a < N_ACTIONS:
                raise ValueError(f"action {a!r} is not an int in 0..{N_ACTIONS - 1}")
        rewards = [0.0] * n
        carrying, held = self._carrying, self._held
        # a holding robot does nothing until every robot holds
        moving = [carrying or not h for h in held]
        for i in range(n):
            self._command(i, actions[i] if moving[i] else STAND)
        fast = self._fast
        cp_step, cp_space = lib.cpSpaceStep, fast._space
        for _ in range(self.substeps):
            # pymunk's Space.step is chipmunk's plus Python bookkeeping (checking new
            # bodies, adding and removing what callbacks scheduled) that has nothing to do
            # here but after a build or a grasp: our callbacks only set flags
            if self._added:
                self._space.step(DT)
                self._added = False
            else:
                cp_step(cp_space, DT)
            if self._crashed:
                break
            if self._touched:
                for i in self._touched:
                    self._grasp(i)
                    rewards[i] += GRASP_REWARD
                    moving[i] = False
                    self._command(i, STAND)
                self._touched = []
                if all(held):
                    self._carrying = True
        set_v, set_w = lib.cpBodySetVelocity, lib.cpBodySetAngularVelocity
        for body in fast.bodies:  # every action ends at rest (the control bodies
            set_v(body, _ZERO)  # get their next command before anything moves)
            set_w(body, 0.0)
        self._t += 1
        if self._crashed:
            self._outcome = COLLISION
            for i in range(n):
                rewards[i] += self.collision_reward
        elif self._carrying and self._box_in_goal():
            self._outcome = DELIVERED
            for i in range(n):
                rewards[i] += DELIVERY_REWARD
        terminated = self._outcome is not None
        truncated = not terminated and self._t >= self.max_steps
        if truncated:
            self._outcome = STEP_LIMIT
        self._done = terminated or truncated
        self._sense()
        return _new(StepResult, (self._joint, tuple(rewards), terminated, truncated, self._obs))

    def _command(self, i: int, action: int) -> None:
        """Robot ``i`` moves as ``action`` says for the rest of the step (a forward move keeps
        the heading it starts with: nothing turns it meanwhile).  A free robot starts at the
        commanded velocity (its motors have no lag at this time scale), so ``substeps``
        physics steps move it exactly 50 mm or 25 degrees in free space."""
        fast = self._fast
        control, body = fast.controls[i], fast.robots[i]
        if action == FORWARD:
            th = lib.cpBodyGetAngle(body)
            v = (self._speed * math.cos(th), self._speed * math.sin(th))
            w = 0.0
        else:
            v = _ZERO
            w = -self._omega if action == TURN_CW else (self._omega if action == TURN_CCW else 0.0)
        set_v, set_w = lib.cpBodySetVelocity, lib.cpBodySetAngularVelocity
        set_v(control, v)
        set_w(control, w)
        if not self._held[i]:  # a holder moves with the box: the joints carry it
            set_v(body, v)
            set_w(body, w)

    def _box_in_goal(self) -> bool:
        p = lib.cpBodyGetPosition(self._fast.box)
        x, y = p.x, p.y
        x0, x1, y0, y1 = self.layout.goal
        return x0 <= x <= x1 and y0 <= y <= y1

    # -- sensing (eq. 25) ---------------------------------------------------------------------
    def _sense(self) -> None:
        """Every robot's 8 values; the joint and per-agent observations."""
        fast, rays, r, n = self._fast, self._rays, ROBOT_RADIUS, self.n_agents
        query, cp_space, info = lib.cpSpaceSegmentQueryFirst, fast._space, fast._ray
        position, angle, cos, sin = lib.cpBodyGetPosition, lib.cpBodyGetAngle, math.cos, math.sin
        atan2, degrees, bisect_right = math.atan2, math.degrees, bisect.bisect_right
        reach, inf = r + FAR_MM, math.inf
        noise, bnoise = self.sensor_noise, self.bearing_noise
        z = self._rng.normal(size=(n, 7)).tolist() if noise or bnoise else None
        p = position(fast.box)
        bx, by = p.x, p.y
        gx, gy = self._goal_centre
        held = self._held
        rows: list[list[int]] = []
        ranges: list[list[float]] = []
        dists: list[float] = []
        for i in range(n):
            body = fast.robots[i]
            p = position(body)
            px, py = p.x, p.y
            th = angle(body)
            flt = fast.filters[i]
            seen = []
            row = []
            for a in rays:  # the ray casts of _Queries.ray, inline: 5 a robot every step
                t = th + a
                c, s = cos(t), sin(t)
                if query(cp_space, (px + r * c, py + r * s), (px + reach * c, py + reach * s),
                         0.0, flt, info):  # fmt: skip
                    mm = info.alpha * FAR_MM
                    seen.append(mm)
                    row.append(0 if mm < NEAR_MM else (1 if mm < FAR_MM else 2))
                else:
                    seen.append(inf)
                    row.append(2)
            if z is not None:
                zi = z[i]
                row = [range_reading(mm + noise * zi[k]) for k, mm in enumerate(seen)]
            if held[i]:
                dist = self._goal_distance(bx, by)
                tx, ty = gx, gy
            else:
                dist = lib.cpShapePointQuery(fast.box_shape, (px, py), fast._point) - r
                tx, ty = bx, by
            bearing = degrees(atan2(ty - py, tx - px) - th)
            dists.append(dist)
            if z is not None:
                dist += noise * z[i][5]
                bearing += bnoise * z[i][6]
            row.append(bisect_right(DISTANCE_EDGES, dist))
            row.append(bearing_bin(bearing))
            row.append(1 if held[i] else 0)
            rows.append(row)
            ranges.append(seen)
        self._ranges = ranges
        self._dists = dists
        if n == 2:  # the usual team: no loops over the rows
            row0, row1 = rows
            joint = (*row0, *row1)
            if self.observation_mode == "joint":
                self._obs = (joint, joint)
            else:
                self._obs = ((*row0, row1[7]), (*row1, row0[7]))
        else:
            joint = tuple(v for row in rows for v in row)
            if self.observation_mode == "joint":
                self._obs = (joint,) * n
            else:
                flags = [row[7] for row in rows]
                self._obs = tuple(
                    (*row, *(f for j, f in enumerate(flags) if j != i))
                    for i, row in enumerate(rows)
                )
        self._joint = joint

    def _goal_distance(self, x: float, y: float) -> float:
        x0, x1, y0, y1 = self.layout.goal
        dx = max(x0 - x, 0.0, x - x1)
        dy = max(y0 - y, 0.0, y - y1)
        return math.hypot(dx, dy)

    def potentials(self) -> tuple[float, ...]:
        """Each robot's shaping potential (:func:`world.shaping.arena_potential`, ours, not
        the paper's) from the true distances of the current state: its rim's gap to the box,
        or, while it holds, the box's distance to the goal region."""
        return tuple(map(arena_potential, self._held, self._dists))

    # -- views --------------------------------------------------------------------------------
    @property
    def steps(self) -> int:
        return self._t

    @property
    def done(self) -> bool:
        return self._done

    @property
    def outcome(self) -> str | None:
        return self._outcome

    def poses(self) -> tuple[tuple[float, float, float], ...]:
        """Every robot's (x, y, heading in degrees)."""
        return tuple(
            (b.position.x, b.position.y, math.degrees(b.angle) % 360.0) for b in self._robots
        )

    def frame(self) -> dict[str, Any]:
        """``robots`` [[x, y, heading], ...] (mm, degrees), ``grasps`` [0/1, ...], ``box``
        [x, y, angle], ``carrying``, ``ranges`` (per robot, per sensor: mm to what the ray
        hit, or -1 beyond its 300 mm) and ``readings`` (the l values)."""
        bx, by = self._box.position
        return {
            "robots": [[x, y, h] for x, y, h in self.poses()],
            "grasps": [1 if h else 0 for h in self._held],
            "box": [bx, by, math.degrees(self._box.angle) % 360.0],
            "carrying": self._carrying,
            "ranges": [[-1.0 if math.isinf(m) else m for m in row] for row in self._ranges],
            "readings": [list(self._joint[8 * i : 8 * i + 5]) for i in range(self.n_agents)],
        }

    def scene(self) -> dict[str, Any]:
        """The room (``width``, ``height``, ``obstacles`` as polygons, the box's footprint
        ``target`` and the ``goal`` region as [x0, x1, y0, y1], named ``starts``) and the
        robots' geometry and sensing constants."""
        return {
            "kind": self.kind,
            **self.layout.to_dict(),
            "agents": self.n_agents,
            "robot_radius": ROBOT_RADIUS,
            "sensor_angles": list(SENSOR_ANGLES),
            "sensor_range": FAR_MM,
            "near": NEAR_MM,
            "far": FAR_MM,
            "distance_edges": list(DISTANCE_EDGES),
            "bearing_bin": BEARING_BIN_DEG,
            "observation": self.observation_mode,
        }

    def test_starts(self) -> tuple[Start, ...]:
        """The layout's named starts for this many robots (Table 2's tests), in file order."""
        return self._tests

    def is_free(self, start: Start, gap: float = 0.0) -> bool:
        """Whether every robot of ``start`` has its rim ``gap`` mm clear of walls, obstacles,
        the box and the other robots (a start the world accepts, with a margin)."""
        r = ROBOT_RADIUS
        sensed = pymunk.ShapeFilter(mask=_CAT_WALL | _CAT_OBSTACLE | _CAT_BOX)
        for k, pose in enumerate(start):
            x, y = float(pose[0]), float(pose[1])
            if not (r + gap < x < self.layout.width - r - gap):
                return False
            if not (r + gap < y < self.layout.height - r - gap):
                return False
            if self._starts_space.point_query_nearest((x, y), r + gap, sensed) is not None:
                return False
            for other in start[k + 1 :]:
                if math.hypot(x - float(other[0]), y - float(other[1])) < 2 * r + gap:
                    return False
        return True

    def evaluation_starts(self) -> dict[str, tuple[Start, ...]]:
        """The held-out sets (:mod:`world.arena_sets`): ``tests`` (Table 2), ``perturbed``
        (30 perturbed tests), ``random`` (100 starts, 210 mm rule), read from the built-in
        arena's committed file or, for other layouts, drawn by the same rules; then the
        same sets again as ``<set>-noisy`` (:meth:`evaluation_overrides`: sensor noise)."""
        if self._eval_starts is None:
            sets = arena_sets.load_sets(self.layout.name, self.n_agents)
            if sets is None or (sets.get("tests") or ()) != self._tests:
                made = arena_sets.make_sets(self)["sets"]
                sets = {
                    k: tuple(tuple(tuple(c for c in p) for p in s) for s in v["starts"])
                    for k, v in made.items()
                }
            if not self._tests:
                sets.pop("tests", None)
            sets = {k: v for k, v in sets.items() if v}
            noisy = {k + arena_sets.NOISY_SUFFIX: v for k, v in sets.items()}
            self._eval_starts = {**sets, **noisy}
        return self._eval_starts

    def evaluation_overrides(self, name: str) -> dict[str, float]:
        """World settings an evaluation set plays with: ``<set>-noisy``, sensor noise 10 mm
        and bearing noise 5 degrees (:data:`world.arena_sets.NOISY`); others none."""
        return dict(arena_sets.NOISY) if name.endswith(arena_sets.NOISY_SUFFIX) else {}

    def render_ansi(self, cell: float = 100.0) -> str:
        """The room as text, top first, ``cell`` mm a character: '#' walls and obstacles,
        '=' the goal region, 'T' the box, digits the robots (an arrow after the legend)."""
        lay = self.layout
        cols, rows = math.ceil(lay.width / cell), math.ceil(lay.height / cell)
        space = self._space
        statics = pymunk.ShapeFilter(mask=_CAT_WALL | _CAT_OBSTACLE)
        box = pymunk.ShapeFilter(mask=_CAT_BOX)
        where = {}
        for i, (x, y, _) in enumerate(self.poses()):
            where[(min(cols - 1, int(x // cell)), min(rows - 1, int(y // cell)))] = str(i + 1)
        gx0, gx1, gy0, gy1 = lay.goal
        lines = []
        for row in range(rows - 1, -1, -1):
            chars = []
            for col in range(cols):
                x, y = col * cell, row * cell
                bb = pymunk.BB(x + 1.0, y + 1.0, x + cell - 1.0, y + cell - 1.0)
                if (col, row) in where:
                    chars.append(where[(col, row)])
                elif space.bb_query(bb, statics):
                    chars.append("#")
                elif space.bb_query(bb, box):
                    chars.append("T")
                elif gx0 <= x + cell / 2 <= gx1 and gy0 <= y + cell / 2 <= gy1:
                    chars.append("=")
                else:
                    chars.append(".")
            lines.append("".join(chars))
        arrows = "  ".join(
            f"{i + 1}:{h:.0f}deg{' holds' if g else ''}"
            for i, ((_, _, h), g) in enumerate(zip(self.poses(), self._held, strict=True))
        )
        lines.append(f"step {self._t}  {arrows}")
        return "\n".join(lines) + "\n"
