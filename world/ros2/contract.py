"""The ROS 2 contract: every topic name, message type, QoS, frame and unit of wolfpack's ROS 2
edge, and the conversions between the arena's units and ROS's, in one place.

The arena (:mod:`world.arena`) measures in millimetres and degrees; ROS in metres and radians
(REP 103: x forward, y left, z up, angles counter-clockwise) with the frames of REP 105
(``map``, each robot's ``<ns>/odom`` and ``<ns>/base_link``).  Per robot ``i`` (namespace
``robot_{i}`` unless a spec says otherwise):

========================  =========================  ===========================================
topic                     type                       what
========================  =========================  ===========================================
``/<ns>/cmd_vel``         geometry_msgs/Twist        in: ``linear.x`` m/s, ``angular.z`` rad/s
``/<ns>/odom``            nav_msgs/Odometry          pose in ``<ns>/odom`` (= ``map`` in the sim)
``/<ns>/sonar_<k>``       sensor_msgs/Range          k = 0..4, left to right (+90..-90 degrees)
``/<ns>/grasp``           std_msgs/Bool              the gripper holds the box
``/<ns>/bumper``          std_msgs/Bool              the robot touched something (a collision)
``/box/pose``             geometry_msgs/PoseStamped  the box's centre and heading in ``map``
``/arena/markers``        visualization_msgs/        walls, obstacles, goal region, box (latched)
                          MarkerArray
``/clock``                rosgraph_msgs/Clock        synchronous mode only (``use_sim_time``)
``/sim/reset``            geometry_msgs/PoseArray    in (sim only): every robot's start in ``map``
========================  =========================  ===========================================

A *step* of readings is one message on every reading topic (odometry, five ranges, grasp and
bumper of every robot, the box) with one ``header.stamp``, the time the readings were taken;
the world takes a step's readings as a set with one stamp (:mod:`world.ros2.link`).

The ROADMAP's rmw_zenoh future: a bridge configuration could be generated from
:class:`Topics` and this module's types, nothing else names a topic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseArray, PoseStamped, Quaternion, Twist
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Range
from std_msgs.msg import Bool, ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from world.arena import (
    DT,
    FAR_MM,
    FORWARD,
    FORWARD_MM,
    ROBOT_RADIUS,
    SENSOR_ANGLES,
    STAND,
    TURN_CCW,
    TURN_CW,
    TURN_DEG,
)

# -- names ------------------------------------------------------------------------------------
MAP_FRAME = "map"
NAMESPACE = "robot_{i}"
SONARS = len(SENSOR_ANGLES)


@dataclass(frozen=True)
class Topics:
    """Topic and frame names of a team (``namespace``: a format with ``{i}``, the robot's
    index; a real robot's own names go here, the one place that names them)."""

    namespace: str = NAMESPACE
    cmd_vel: str = "cmd_vel"
    odom: str = "odom"
    sonar: str = "sonar_{k}"  # a ROS 2 name token may not start with a digit
    grasp: str = "grasp"
    bumper: str = "bumper"
    box: str = "/box/pose"
    markers: str = "/arena/markers"
    clock: str = "/clock"
    reset: str = "/sim/reset"

    def __post_init__(self) -> None:
        if "{i}" not in self.namespace:
            raise ValueError(f"a namespace needs {{i}} (the robot's index), got {self.namespace!r}")
        probe = self.namespace.format(i=0)
        if not probe or not all(c.isalnum() or c in "_/" for c in probe) or probe[0].isdigit():
            raise ValueError(f"namespace {self.namespace!r} does not make a ROS 2 name")

    def ns(self, i: int) -> str:
        return self.namespace.format(i=i).strip("/")

    def robot(self, i: int, suffix: str) -> str:
        return f"/{self.ns(i)}/{suffix}"

    def cmd_vel_of(self, i: int) -> str:
        return self.robot(i, self.cmd_vel)

    def odom_of(self, i: int) -> str:
        return self.robot(i, self.odom)

    def sonar_of(self, i: int, k: int) -> str:
        return self.robot(i, self.sonar.format(k=k))

    def grasp_of(self, i: int) -> str:
        return self.robot(i, self.grasp)

    def bumper_of(self, i: int) -> str:
        return self.robot(i, self.bumper)

    def odom_frame(self, i: int) -> str:
        return f"{self.ns(i)}/odom"

    def base_frame(self, i: int) -> str:
        return f"{self.ns(i)}/base_link"

    def sonar_frame(self, i: int, k: int) -> str:
        return f"{self.ns(i)}/sonar_{k}"

    def readings(self, n_agents: int) -> list[str]:
        """Every topic of one step's readings, in a fixed order."""
        out = []
        for i in range(n_agents):
            out += [self.odom_of(i), *(self.sonar_of(i, k) for k in range(SONARS))]
            out += [self.grasp_of(i), self.bumper_of(i)]
        return [*out, self.box]


# -- QoS --------------------------------------------------------------------------------------
# Commands and readings are reliable: a lost message would change a synchronous run.  Keep-last
# 10: a reader that falls behind in real time gets the newest, not an unbounded queue.
RELIABLE = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
# What a late subscriber must still get (the room's markers, the newest clock).
LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
QOS = {"cmd_vel": RELIABLE, "readings": RELIABLE, "markers": LATCHED, "clock": LATCHED,
       "reset": RELIABLE}  # fmt: skip

# -- units (REP 103) --------------------------------------------------------------------------
MM_PER_M = 1000.0


def m(mm: float) -> float:
    """Millimetres to metres."""
    return mm / MM_PER_M


def mm(metres: float) -> float:
    """Metres to millimetres."""
    return metres * MM_PER_M


def quaternion(yaw: float) -> Quaternion:
    """A rotation of ``yaw`` radians about z."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def yaw_of(q: Quaternion) -> float:
    """The rotation about z of ``q`` (radians, -pi..pi)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


NS_PER_S = 1_000_000_000


def stamp(ns: int) -> Time:
    return Time(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)


def stamp_ns(t: Time) -> int:
    return t.sec * NS_PER_S + t.nanosec


# -- the arena's actions as velocities ------------------------------------------------------
def action_period(substeps: int) -> float:
    """Seconds one action lasts (``substeps`` physics steps of :data:`world.arena.DT`)."""
    return substeps * DT


def action_twist(action: int, substeps: int) -> tuple[float, float]:
    """(``linear.x`` m/s, ``angular.z`` rad/s) that carry out ``action`` over one period: the
    arena's own speeds (50 mm forward, 25 degree turns, clockwise negative)."""
    period = substeps * DT
    if action == FORWARD:
        return m(FORWARD_MM / period), 0.0
    omega = math.radians(TURN_DEG) / period
    if action == TURN_CW:
        return 0.0, -omega
    if action == TURN_CCW:
        return 0.0, omega
    if action == STAND:
        return 0.0, 0.0
    raise ValueError(f"action {action!r} is not one of the arena's 0..3")


def action_of_twist(v: float, w: float, substeps: int, rel: float = 1e-9) -> int | None:
    """The arena action whose velocities ``(v, w)`` are (to ``rel``), or None."""
    for action in (STAND, FORWARD, TURN_CW, TURN_CCW):
        av, aw = action_twist(action, substeps)
        if math.isclose(v, av, rel_tol=rel, abs_tol=1e-12) and math.isclose(
            w, aw, rel_tol=rel, abs_tol=1e-12
        ):
            return action
    return None


def twist(v: float, w: float) -> Twist:
    t = Twist()
    t.linear.x, t.angular.z = float(v), float(w)
    return t


ZERO_TWIST = (0.0, 0.0)

# -- sensors ----------------------------------------------------------------------------------
SONAR_MIN_M = 0.0  # the arena's rays start at the rim
SONAR_MAX_M = m(FAR_MM)  # and see 300 mm (eq. 25: near < 100 mm, medium < 300 mm, far)
SONAR_FOV = math.radians(30.0)  # drawn cone; the sim casts one ray along the axis
KHEPERA_US_RANGE_M = (0.20, 4.0)  # a real Khepera III's ultrasonic sensors (docs/ros2.md)


class ReadingError(RuntimeError):
    """A reading the world cannot use, or none: ``topic`` and ``reason`` (a counter's key:
    ``silent``, ``nan``, ``out-of-range``, ``frame``).  A RuntimeError: the world process
    exits 1, and ``wolfpack up`` may restart it from its newest checkpoint."""

    def __init__(self, topic: str, reason: str, detail: str) -> None:
        super().__init__(f"{topic}: {detail}")
        self.topic, self.reason = topic, reason


def range_mm(msg: Range, topic: str) -> float:
    """A sonar reading in millimetres from the sensor (its rim): +inf for nothing in range,
    -inf for too close to measure (REP 117); NaN, or a finite value outside
    [min_range, max_range], is a :class:`ReadingError`."""
    r = msg.range
    if math.isnan(r):
        raise ReadingError(topic, "nan", "range is NaN")
    if math.isinf(r):
        return r
    if not msg.min_range <= r <= msg.max_range:
        raise ReadingError(
            topic,
            "out-of-range",
            f"range {r} m outside [{msg.min_range}, {msg.max_range}]",
        )
    return mm(r)


def pose_mm(pose: Pose, topic: str, width: float, height: float) -> tuple[float, float, float]:
    """(x mm, y mm, yaw rad) of a pose in the room's frame; NaN/inf, a point more than a
    robot's diameter outside the room or a quaternion that is not a unit one:
    :class:`ReadingError`."""
    p, q = pose.position, pose.orientation
    values = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
    if not all(math.isfinite(v) for v in values):
        raise ReadingError(topic, "nan", f"pose has NaN or inf: {values}")
    x, y = mm(p.x), mm(p.y)
    margin = 2 * ROBOT_RADIUS
    if not (-margin <= x <= width + margin and -margin <= y <= height + margin):
        raise ReadingError(topic, "out-of-range", f"({x:.1f}, {y:.1f}) mm is outside the room")
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if abs(norm - 1.0) > 1e-3:
        raise ReadingError(topic, "out-of-range", f"orientation is not a unit quaternion ({norm})")
    return x, y, yaw_of(q)


# -- messages (what the sim and the bridge publish) -------------------------------------------
def odometry(topics: Topics, i: int, t: Time, x: float, y: float, yaw: float,
             v: float = 0.0, w: float = 0.0) -> Odometry:  # fmt: skip
    """Robot ``i``'s pose (``x``, ``y`` mm, ``yaw`` rad in the room) and twist (m/s, rad/s in
    ``base_link``)."""
    msg = Odometry()
    msg.header.stamp = t
    msg.header.frame_id = topics.odom_frame(i)
    msg.child_frame_id = topics.base_frame(i)
    msg.pose.pose.position = Point(x=m(x), y=m(y), z=0.0)
    msg.pose.pose.orientation = quaternion(yaw)
    msg.twist.twist.linear.x, msg.twist.twist.angular.z = float(v), float(w)
    return msg


def sonar(topics: Topics, i: int, k: int, t: Time, reading_mm: float) -> Range:
    """Sonar ``k`` of robot ``i``: ``reading_mm`` from its rim, or inf (nothing in range)."""
    msg = Range()
    msg.header.stamp = t
    msg.header.frame_id = topics.sonar_frame(i, k)
    msg.radiation_type = Range.ULTRASOUND
    msg.field_of_view = SONAR_FOV
    msg.min_range, msg.max_range = SONAR_MIN_M, SONAR_MAX_M
    r = m(reading_mm) if math.isfinite(reading_mm) else math.inf
    msg.range = min(r, SONAR_MAX_M) if math.isfinite(r) else r
    return msg


def flag(value: bool) -> Bool:
    return Bool(data=bool(value))


def box_pose(t: Time, x: float, y: float, yaw: float) -> PoseStamped:
    msg = PoseStamped()
    msg.header.stamp = t
    msg.header.frame_id = MAP_FRAME
    msg.pose.position = Point(x=m(x), y=m(y), z=0.0)
    msg.pose.orientation = quaternion(yaw)
    return msg


def clock(t: Time) -> Clock:
    return Clock(clock=t)


def start_poses(t: Time, start) -> PoseArray:
    """A start (poses [x mm, y mm, heading degrees]) as the sim's reset message."""
    msg = PoseArray()
    msg.header.stamp = t
    msg.header.frame_id = MAP_FRAME
    for pose in start:
        heading = math.radians(float(pose[2])) if len(pose) > 2 else math.pi / 2
        msg.poses.append(
            Pose(position=Point(x=m(float(pose[0])), y=m(float(pose[1])), z=0.0),
                 orientation=quaternion(heading))
        )  # fmt: skip
    return msg


def start_of(msg: PoseArray) -> tuple[tuple[float, float, float], ...]:
    """The start a reset message asks for, in the arena's units (mm, degrees)."""
    return tuple(
        (mm(p.position.x), mm(p.position.y), math.degrees(yaw_of(p.orientation))) for p in msg.poses
    )


def _colour(r: float, g: float, b: float, a: float = 1.0) -> ColorRGBA:
    return ColorRGBA(r=r, g=g, b=b, a=a)


def markers(t: Time, scene: dict, box: tuple[float, float, float] | None = None) -> MarkerArray:
    """The room of ``scene`` (:meth:`world.arena.Arena.scene`) for RViz: walls, obstacles, the
    goal region and the box (at ``box``: x, y mm, yaw rad; else where it starts)."""
    out = MarkerArray()

    def marker(ns: str, ident: int, kind: int, colour: ColorRGBA) -> Marker:
        mk = Marker()
        mk.header.stamp, mk.header.frame_id = t, MAP_FRAME
        mk.ns, mk.id, mk.type, mk.action = ns, ident, kind, Marker.ADD
        mk.pose.orientation.w = 1.0
        mk.color = colour
        return mk

    w, h = scene["width"], scene["height"]
    walls = marker("walls", 0, Marker.LINE_STRIP, _colour(0.2, 0.2, 0.2))
    walls.scale.x = 0.02
    corners = ((0, 0), (w, 0), (w, h), (0, h), (0, 0))
    walls.points = [Point(x=m(x), y=m(y), z=0.0) for x, y in corners]
    out.markers.append(walls)
    for k, poly in enumerate(scene.get("obstacles", [])):
        ob = marker("obstacles", k, Marker.LINE_STRIP, _colour(0.4, 0.4, 0.4))
        ob.scale.x = 0.02
        ob.points = [Point(x=m(x), y=m(y), z=0.0) for x, y in [*poly, poly[0]]]
        out.markers.append(ob)
    gx0, gx1, gy0, gy1 = scene["goal"]
    goal = marker("goal", 0, Marker.CUBE, _colour(0.1, 0.7, 0.2, 0.4))
    goal.pose.position = Point(x=m((gx0 + gx1) / 2), y=m((gy0 + gy1) / 2), z=0.0)
    goal.scale.x, goal.scale.y, goal.scale.z = m(gx1 - gx0), m(gy1 - gy0), 0.005
    out.markers.append(goal)
    tx0, tx1, ty0, ty1 = scene["target"]
    bx, by, byaw = box if box is not None else ((tx0 + tx1) / 2, (ty0 + ty1) / 2, 0.0)
    cube = marker("box", 0, Marker.CUBE, _colour(0.8, 0.5, 0.1))
    cube.pose.position = Point(x=m(bx), y=m(by), z=0.05)
    cube.pose.orientation = quaternion(byaw)
    cube.scale.x, cube.scale.y, cube.scale.z = m(tx1 - tx0), m(ty1 - ty0), 0.1
    out.markers.append(cube)
    return out


def frame_messages(
    topics: Topics,
    t: Time,
    frame: dict,
    bumpers,
    twists=None,
) -> list[tuple[str, object]]:
    """One step's readings, (topic, message) in the order of :meth:`Topics.readings` with
    each robot's grasp and bumper after its sonars, from an arena frame
    (:meth:`world.arena.Arena.frame`: robots [x, y, heading degrees], ``ranges`` in mm or -1,
    ``grasps``, ``box`` [x, y, degrees]); ``twists``: each robot's (m/s, rad/s) for its
    odometry (default at rest)."""
    out: list[tuple[str, object]] = []
    for i, ((x, y, heading), ranges) in enumerate(zip(frame["robots"], frame["ranges"],
                                                      strict=True)):  # fmt: skip
        v, w = twists[i] if twists is not None else ZERO_TWIST
        out.append((topics.odom_of(i), odometry(topics, i, t, x, y, math.radians(heading), v, w)))
        for k, r in enumerate(ranges):
            out.append((topics.sonar_of(i, k), sonar(topics, i, k, t, math.inf if r < 0 else r)))
        out.append((topics.grasp_of(i), flag(frame["grasps"][i])))
        out.append((topics.bumper_of(i), flag(bumpers[i])))
    bx, by, bdeg = frame["box"]
    out.append((topics.box, box_pose(t, bx, by, math.radians(bdeg))))
    return out


def type_name(msg) -> str:
    """``sensor_msgs/msg/Range`` for a Range (the name rosbag2 and ``ros2 topic`` use)."""
    return f"{type(msg).__module__.split('.')[0]}/msg/{type(msg).__name__}"
