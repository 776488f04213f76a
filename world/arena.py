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

The rules are here; the vocabulary and the room's file are :mod:`world.arena_types`, the
pymunk space :mod:`world.arena_physics`, eq. 25's readings :mod:`world.arena_sensing` (pure:
the bins from distances and angles), the text picture :mod:`world.arena_render`.  Their
public names are also importable from here (``from world.arena import Arena, load_arena,
distance_bin, ...``).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pymunk
from pymunk._chipmunk import lib

from world import arena_sets
from world.arena_physics import (
    ZERO,
    ChipmunkQueries,
    StartsSpace,
    build_room,
    place,
    sensor_filters,
    weld,
)
from world.arena_render import draw_room
from world.arena_sensing import (
    BEARING_BIN_DEG,
    DISTANCE_EDGES,
    FAR_MM,
    NEAR_MM,
    SENSOR_ANGLES,
    bearing_bin,
    bearing_deg,
    distance_bin,
    goal_distance,
    observation_spaces,
    range_reading,
    robot_values,
    team_observations,
)
from world.arena_types import (
    ACTION_NAMES,
    BOX_MASS,
    COLLISION,
    DELIVERY_REWARD,
    DT,
    FORWARD,
    FORWARD_MM,
    GRASP_REWARD,
    MAX_AGENTS,
    MIX_TESTS_SHARE,
    N_ACTIONS,
    OBSERVATIONS,
    ROBOT_DIAMETER,
    ROBOT_MASS,
    ROBOT_RADIUS,
    STAND,
    START_CLEARANCE,
    START_MODES,
    START_SEPARATION,
    SUBSTEPS,
    TURN_CCW,
    TURN_CW,
    TURN_DEG,
    ArenaLayout,
    Rect,
    builtin_arenas,
    load_arena,
)
from world.base import DELIVERED, STEP_LIMIT, Observation, Start, StepResult, World
from world.shaping import arena_potential

__all__ = [  # the rules, and the public names of the modules the arena is made of
    "ACTION_NAMES", "BEARING_BIN_DEG", "BOX_MASS", "COLLISION", "DELIVERY_REWARD",
    "DISTANCE_EDGES", "DT", "FAR_MM", "FORWARD", "FORWARD_MM", "GRASP_REWARD", "MAX_AGENTS",
    "MIX_TESTS_SHARE", "NEAR_MM", "N_ACTIONS", "OBSERVATIONS", "ROBOT_DIAMETER", "ROBOT_MASS",
    "ROBOT_RADIUS", "SEED_LIMIT", "SENSOR_ANGLES", "STAND", "START_CLEARANCE", "START_MODES",
    "START_SEPARATION", "SUBSTEPS", "TURN_CCW", "TURN_CW", "TURN_DEG", "Arena", "ArenaLayout",
    "Rect", "bearing_bin", "bearing_deg", "builtin_arenas", "distance_bin", "goal_distance",
    "load_arena", "range_reading", "robot_values", "team_observations",
]  # fmt: skip

# Seeds and episode numbers are below 2**64, so that a training generator's entropy,
# [seed] or [seed, episode], is at most four 32-bit words: it can never be the entropy of a
# held-out set's generator (world.arena_sets.held_out_rng: five words, a spawn key last).
SEED_LIMIT = 1 << 64

_new = tuple.__new__  # builds a named tuple without its argument parsing (every step)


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
        self.state_space, self.observation_space = observation_spaces(n_agents, observation)
        # motion per physics step
        self._speed = FORWARD_MM / (substeps * DT)
        self._omega = math.radians(TURN_DEG) / (substeps * DT)
        self._rays = tuple(math.radians(a) for a in SENSOR_ANGLES)
        self._goal_centre = layout.goal_centre
        self._filters = sensor_filters(n_agents)
        self.seed(seed)
        self._eval_starts: dict[str, tuple[Start, ...]] | None = None
        self._t, self._done, self._outcome = 0, True, None
        self._joint: Observation = ()
        self._obs: tuple[Observation, ...] = ()
        self._ranges: list[list[float]] = []
        self._dists: list[float] = []  # per robot: the true distance d bins (no noise)
        self._starts_space = StartsSpace(layout)
        self._build()

    # -- physics ------------------------------------------------------------------------------
    def _build(self) -> None:
        """A fresh space (:func:`world.arena_physics.build_room`), its collisions reported to
        this arena; the robots are placed by :meth:`reset`."""
        room = build_room(
            self.layout,
            self.n_agents,
            on_crash=self._on_crash,
            on_box_crash=self._on_box_crash,
            on_touch_box=self._on_touch_box,
        )
        self._room = room
        self._space, self._box, self._box_shape = room.space, room.box, room.box_shape
        self._fast = ChipmunkQueries(
            room.space, room.box, room.box_shape, room.robots, room.controls, self._filters
        )
        self._robots, self._controls, self._robot_of = room.robots, room.controls, room.robot_of
        self._added = True  # the next physics step is pymunk's own (see step)
        self._held = [False] * self.n_agents
        self._carrying = False
        self._crashed = False
        self._touched: list[int] = []
        self._twists: Sequence[tuple[float, float]] | None = None  # during drive()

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
        weld(self._space, self._robots[i], self._box)
        self._added = True
        self._held[i] = True

    # -- episode ----------------------------------------------------------------------------
    def seed(self, seed: int | None) -> None:
        if seed is not None and not 0 <= seed < SEED_LIMIT:
            raise ValueError(f"an arena's seed is in 0..2**64 - 1, got {seed}")
        self._seed = 0 if seed is None else int(seed)
        self._rng = np.random.default_rng(None if seed is None else self._seed)
        self._cycle = 0

    def _episode_rng(self, episode: int) -> np.random.Generator:
        """Episode ``episode``'s generator: seeded from (seed, episode) alone."""
        if not 0 <= episode < SEED_LIMIT:
            raise ValueError(f"an episode number is in 0..2**64 - 1, got {episode}")
        return np.random.default_rng([self._seed, int(episode)])

    def reset(self, start: Start | None = None, *, episode: int | None = None) -> Observation:
        """Start from ``start`` (poses [x, y, heading]; None: :meth:`training_start`); with
        ``episode``, the episode's generator is seeded from (seed, episode)."""
        if start is None:
            start = self.training_start(episode)
        elif episode is not None:
            self._rng = self._episode_rng(episode)
        if len(start) != self.n_agents:
            raise ValueError(f"a start needs {self.n_agents} poses, got {len(start)}")
        self._build()
        place(self._room, start)
        self._t = 0
        self._done = False
        self._outcome = None
        self._sense()
        return self._joint

    def training_start(self, episode: int | None = None) -> Start:
        """The start :meth:`reset` plays when given none, as ``starts`` says, drawn from the
        generator (with ``episode``: first seeded from (seed, episode), as reset seeds it).
        It moves only the generator (and the tests' cycle), not the physics: training's
        starts can be studied without stepping anything."""
        if episode is not None:
            self._rng = self._episode_rng(episode)
        mode = self.starts_mode
        if mode == "mix":  # one draw decides, then the same generator places the robots
            if float(self._rng.random()) < self.tests_share:
                return self._tests[int(self._rng.integers(len(self._tests)))]
            return self.random_start(self._rng, self.start_clearance)
        if mode == "random":
            return self.random_start(self._rng, self.start_clearance)
        if mode == "tests":
            k = episode if episode is not None else self._cycle
            self._cycle = k + 1
            return self._tests[k % len(self._tests)]
        return self.layout.starts[mode]

    def random_start(self, rng: np.random.Generator, clearance: float = START_CLEARANCE) -> Start:
        """Uniform poses whose rims lie ``clearance`` (default :data:`START_CLEARANCE`, four
        moves) from walls, obstacles and the box and :data:`START_SEPARATION` from each
        other (110 mm with more than four robots, which do not fit otherwise); headings
        uniform."""
        lay, r, c = self.layout, ROBOT_RADIUS, clearance
        apart = 2 * r + (START_SEPARATION if self.n_agents <= 4 else 110.0)
        # rng.uniform(lo, hi) is lo + (hi - lo) * rng.random(), the same double (numpy's C
        # code does just that), at half the cost of the call
        rand, clear = rng.random, self._starts_space.clear
        x0, y0 = r + c, r + c
        xs, ys = (lay.width - r - c) - x0, (lay.height - r - c) - y0
        for _ in range(1000):
            poses: list[tuple[float, float, float]] = []
            for _ in range(200 * self.n_agents):  # then start over: earlier poses may block
                x = x0 + xs * rand()
                y = y0 + ys * rand()
                heading = 0.0 + 360.0 * rand()
                if not clear(x, y, r + c):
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
        self._check_step(actions)
        n = self.n_agents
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
            set_v(body, ZERO)  # get their next command before anything moves)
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

    def drive(self, twists: Sequence[tuple[float, float]]) -> StepResult:
        """One step with robot i moving at ``twists[i]`` = (mm/s along its heading, rad/s)
        in place of an action: the same physics, rules and rewards as :meth:`step` (a holder
        does nothing until every robot holds).  For a simulator driven by velocity commands
        (the ROS 2 sim, world.ros2.sim); training uses :meth:`step`."""
        if len(twists) != self.n_agents:
            raise ValueError(f"expected {self.n_agents} twists, got {len(twists)}")
        self._twists = twists
        try:
            return self.step([FORWARD] * self.n_agents)  # FORWARD reads the twist
        finally:
            self._twists = None

    def _command(self, i: int, action: int) -> None:
        """Robot ``i`` moves as ``action`` says for the rest of the step (a forward move keeps
        the heading it starts with: nothing turns it meanwhile), or as its twist says during
        :meth:`drive`.  A free robot starts at the commanded velocity (its motors have no lag
        at this time scale), so ``substeps`` physics steps move it exactly 50 mm or 25 degrees
        in free space."""
        fast = self._fast
        control, body = fast.controls[i], fast.robots[i]
        if action == FORWARD:
            th = lib.cpBodyGetAngle(body)
            if self._twists is None:
                v = (self._speed * math.cos(th), self._speed * math.sin(th))
                w = 0.0
            else:
                speed, w = self._twists[i]
                v = (speed * math.cos(th), speed * math.sin(th))
        else:
            v = ZERO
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

    # -- sensing (eq. 25, world.arena_sensing) ------------------------------------------------
    def _sense(self) -> None:
        """Every robot's 8 values (:func:`world.arena_sensing.robot_values`, inline: this
        runs every step; a test holds the two equal); the joint and per-agent observations."""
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
            for a in rays:  # the ray casts of ChipmunkQueries.ray, inline: 5 a robot every step
                t = th + a
                c, s = cos(t), sin(t)
                if query(cp_space, (px + r * c, py + r * s), (px + reach * c, py + reach * s),
                         0.0, flt, info):  # fmt: skip
                    mm = info.alpha * FAR_MM
                    seen.append(mm)
                    row.append(0 if mm < NEAR_MM else (1 if mm < FAR_MM else 2))  # range_reading
                else:
                    seen.append(inf)
                    row.append(2)
            if z is not None:
                zi = z[i]
                row = [range_reading(mm + noise * zi[k]) for k, mm in enumerate(seen)]
            if held[i]:
                dist = goal_distance(self.layout.goal, bx, by)
                tx, ty = gx, gy
            else:
                dist = lib.cpShapePointQuery(fast.box_shape, (px, py), fast._point) - r
                tx, ty = bx, by
            bearing = degrees(atan2(ty - py, tx - px) - th)  # bearing_deg, inline
            dists.append(dist)
            if z is not None:
                dist += noise * z[i][5]
                bearing += bnoise * z[i][6]
            row.append(bisect_right(DISTANCE_EDGES, dist))  # distance_bin, inline
            row.append(bearing_bin(bearing))
            row.append(1 if held[i] else 0)
            rows.append(row)
            ranges.append(seen)
        self._ranges = ranges
        self._dists = dists
        self._joint, self._obs = team_observations(rows, self.observation_mode)

    def potentials(self) -> tuple[float, ...]:
        """Each robot's shaping potential (:func:`world.shaping.arena_potential`, ours, not
        the paper's) from the true distances of the current state: its rim's gap to the box,
        or, while it holds, the box's distance to the goal region."""
        return tuple(map(arena_potential, self._held, self._dists))

    # -- views --------------------------------------------------------------------------------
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
        for k, pose in enumerate(start):
            x, y = float(pose[0]), float(pose[1])
            if not (r + gap < x < self.layout.width - r - gap):
                return False
            if not (r + gap < y < self.layout.height - r - gap):
                return False
            if not self._starts_space.clear(x, y, r + gap):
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
        """The room as text, top first, ``cell`` mm a character
        (:func:`world.arena_render.draw_room`)."""
        return draw_room(self._space, self.layout, self.poses(), self._held, self._t, cell)
