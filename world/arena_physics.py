"""The arena's room in 2-D physics (pymunk): its walls, obstacles, box and robots, the joints
that drive and weld them, the collision handlers' wiring, and the chipmunk C calls every step
makes (:class:`ChipmunkQueries`).  The rules that use them are :class:`world.arena.Arena`'s.

* **Robots**: discs of :data:`world.arena_types.ROBOT_DIAMETER`, each a dynamic body dragged
  by a kinematic control body through a pivot joint and a gear joint (the "tank" pattern:
  setting a dynamic body's velocity directly leaves it sunk into what it pushes).
* **Box**: a dynamic box on the layout's ``target`` footprint; a grasp welds a robot to it
  (:func:`weld`).
* **Filters**: walls, obstacles, robots and the box are shape-filter categories, so that the
  range sensors see walls, obstacles and other robots (:data:`SENSED`), not the box, and
  starts are checked against walls, obstacles and the box (:data:`SOLID`,
  :class:`StartsSpace`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import pymunk
from pymunk._chipmunk import ffi, lib

from world.arena_types import BOX_MASS, ROBOT_MASS, ROBOT_RADIUS, ArenaLayout
from world.base import Start

# collision types, and shape-filter categories for the range sensors
ROBOT, WALL, OBSTACLE, BOX = 1, 2, 3, 4
CAT_WALL, CAT_OBSTACLE, CAT_ROBOT, CAT_BOX = 1, 2, 4, 8
SENSED = CAT_WALL | CAT_OBSTACLE | CAT_ROBOT  # what the range sensors see
SOLID = CAT_WALL | CAT_OBSTACLE | CAT_BOX  # what a start keeps clear of (besides robots)
STATICS = CAT_WALL | CAT_OBSTACLE
_BIG = 1e9  # joint force/torque bounds: the control bodies are obeyed exactly
WALL_THICKNESS = 200.0
_ZERO_VECT = ffi.new("cpVect *")  # (0, 0), a C struct: cffi converts a tuple on every call
ZERO = _ZERO_VECT[0]

Handler = Callable[[pymunk.Arbiter, pymunk.Space, Any], None]


class ChipmunkQueries:
    """The queries :meth:`world.arena.Arena._sense` makes every step, through chipmunk's C
    functions with result structs allocated once: pymunk's public ``segment_query_first``,
    ``point_query`` and ``Body.position`` build a result object (and look the shape up) on
    every call, which costs as much as the query itself.  Same functions, same numbers (a
    test compares them with the public API).  Also the C handles of one built space that
    every step uses: ``robots``, ``controls`` and ``box`` (bodies), ``box_shape``,
    ``filters`` (each robot's sensor filter as a C struct: cffi converts a Python tuple on
    every call)."""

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


def sensor_filters(n_agents: int) -> tuple[pymunk.ShapeFilter, ...]:
    """Robot i's range-sensor filter: sees :data:`SENSED`, never its own shape."""
    return tuple(
        pymunk.ShapeFilter(group=i + 1, categories=CAT_ROBOT, mask=SENSED) for i in range(n_agents)
    )


def add_room(space: pymunk.Space, layout: ArenaLayout) -> None:
    """The four walls (:data:`WALL_THICKNESS` thick, outside the room) and the obstacles, as
    static shapes of ``space``."""
    w, h, t = layout.width, layout.height, WALL_THICKNESS
    wall_filter = pymunk.ShapeFilter(categories=CAT_WALL)
    for x0, x1, y0, y1 in ((-t, 0, -t, h + t), (w, w + t, -t, h + t),
                           (0, w, -t, 0), (0, w, h, h + t)):  # fmt: skip
        s = pymunk.Poly(space.static_body, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
        s.collision_type, s.filter = WALL, wall_filter
        space.add(s)
    obstacle_filter = pymunk.ShapeFilter(categories=CAT_OBSTACLE)
    for poly in layout.obstacles:
        s = pymunk.Poly(space.static_body, poly)
        s.collision_type, s.filter = OBSTACLE, obstacle_filter
        space.add(s)


class StartsSpace:
    """Walls, obstacles and the box where it starts, as static shapes: where starts are
    checked for room (:meth:`clear`)."""

    def __init__(self, layout: ArenaLayout) -> None:
        self.space = space = pymunk.Space()
        add_room(space, layout)
        x0, x1, y0, y1 = layout.target
        box = pymunk.Poly(space.static_body, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
        box.filter = pymunk.ShapeFilter(categories=CAT_BOX)
        space.add(box)
        self._space = space._space
        self._filter = ffi.new("cpShapeFilter *", tuple(pymunk.ShapeFilter(mask=SOLID)))
        self._info = ffi.new("cpPointQueryInfo *")

    def clear(self, x: float, y: float, radius: float) -> bool:
        """Whether a disc of ``radius`` at (x, y) touches no wall, obstacle or box: pymunk's
        ``point_query_nearest((x, y), radius, ShapeFilter(mask=SOLID)) is None``, through
        chipmunk's C function (random starts try it some six times a start)."""
        return not lib.cpSpacePointQueryNearest(
            self._space, (x, y), radius, self._filter[0], self._info
        )


class Room(NamedTuple):
    """One episode's space and the bodies in it (:func:`build_room`)."""

    space: pymunk.Space
    box: pymunk.Body
    box_shape: pymunk.Shape
    robots: list[pymunk.Body]
    controls: list[pymunk.Body]  # robot i's kinematic control body
    robot_of: dict[pymunk.Shape, int]  # robot shape -> agent index


def build_room(
    layout: ArenaLayout,
    n_agents: int,
    *,
    on_crash: Handler,
    on_box_crash: Handler,
    on_touch_box: Handler,
) -> Room:
    """A fresh space: walls, obstacles, the box on its footprint, ``n_agents`` robots (placed
    later by :func:`place`), and the collision handlers: ``on_crash`` when a robot touches a
    wall, an obstacle or another robot, ``on_box_crash`` when the box touches a wall or an
    obstacle, ``on_touch_box`` when a robot touches the box (each at the contact's start)."""
    space = pymunk.Space()
    space.gravity = (0.0, 0.0)
    add_room(space, layout)
    x0, x1, y0, y1 = layout.target
    bw, bh = x1 - x0, y1 - y0
    box = pymunk.Body(BOX_MASS, pymunk.moment_for_box(BOX_MASS, (bw, bh)))
    box.position = layout.target_centre
    box_shape = pymunk.Poly.create_box(box, (bw, bh))
    box_shape.collision_type = BOX
    box_shape.filter = pymunk.ShapeFilter(categories=CAT_BOX)
    space.add(box, box_shape)
    robots, controls, shapes = [], [], {}
    moment = pymunk.moment_for_circle(ROBOT_MASS, 0, ROBOT_RADIUS)
    for i in range(n_agents):
        body = pymunk.Body(ROBOT_MASS, moment)
        shape = pymunk.Circle(body, ROBOT_RADIUS)
        shape.collision_type = ROBOT
        shape.filter = pymunk.ShapeFilter(group=i + 1, categories=CAT_ROBOT)
        control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        pivot = pymunk.PivotJoint(control, body, (0, 0), (0, 0))
        gear = pymunk.GearJoint(control, body, 0.0, 1.0)
        for j in (pivot, gear):
            j.max_bias, j.max_force = 0.0, _BIG
        space.add(body, shape, control, pivot, gear)
        robots.append(body)
        controls.append(control)
        shapes[shape] = i
    space.on_collision(ROBOT, WALL, begin=on_crash)
    space.on_collision(ROBOT, OBSTACLE, begin=on_crash)
    space.on_collision(ROBOT, ROBOT, begin=on_crash)
    space.on_collision(ROBOT, BOX, begin=on_touch_box)
    space.on_collision(BOX, WALL, begin=on_box_crash)
    space.on_collision(BOX, OBSTACLE, begin=on_box_crash)
    return Room(space, box, box_shape, robots, controls, shapes)


def place(room: Room, start: Start) -> None:
    """Put robot i at ``start[i]`` ([x, y] or [x, y, heading in degrees]; heading 90 by
    default), its control body with it; ValueError if a robot overlaps anything."""
    space = room.space
    for body, control, pose in zip(room.robots, room.controls, start, strict=True):
        x, y = float(pose[0]), float(pose[1])
        heading = math.radians(float(pose[2])) if len(pose) > 2 else math.pi / 2
        body.position = control.position = (x, y)
        body.angle = control.angle = heading
    space.reindex_shapes_for_body(room.box)
    for body in room.robots:
        space.reindex_shapes_for_body(body)
    for shape in room.robot_of:
        clear = space.point_query_nearest(
            shape.body.position, ROBOT_RADIUS, pymunk.ShapeFilter(group=shape.filter.group)
        )
        if clear is not None:
            raise ValueError(f"start {[list(p) for p in start]}: a robot overlaps something")


def weld(space: pymunk.Space, body: pymunk.Body, box: pymunk.Body) -> None:
    """Weld ``body`` to ``box`` where it touches it now (a pivot and a gear joint, the two
    bodies no longer colliding).  Not while ``space`` steps (its callbacks run locked)."""
    pivot = pymunk.PivotJoint(body, box, body.position)
    gear = pymunk.GearJoint(body, box, box.angle - body.angle, 1.0)
    for j in (pivot, gear):
        j.collide_bodies = False
    space.add(pivot, gear)
