"""``wolfpack ros2 sim``: the arena's Kheperas (:mod:`world.arena`, pymunk) as ROS 2 robots.

The node speaks only the contract (:mod:`world.ros2.contract`): each robot follows its
``cmd_vel`` and reports odometry, five sonars, grasp and bumper; the box reports its pose;
the room is a latched MarkerArray; ``/sim/reset`` places the robots at a start.  Two clocks:

* **real time** (``clock = "real"``): physics steps of :data:`world.arena.DT` (40 ms) on the
  wall clock; each robot follows its newest Twist, any Twist, as a robot's driver does, and
  stops (zero) when no command came for ``watchdog`` seconds; every step's readings are
  published stamped with the ROS time they were taken.
* **synchronous** (``clock = "sync"``): the node owns the time and publishes ``/clock``; it
  advances physics only when every robot has sent a Twist since the last step, by one action
  period (``substeps`` x 40 ms: the arena's action), then publishes the readings stamped
  with the sim time reached and the new ``/clock``.  A Twist that is one of the arena's four
  actions is carried out by the arena's own step (so a learner over ROS 2 sees the physics
  of the built-in arena, bit for bit); any other is held for the period.  A reset is a step
  too: the readings after it carry the next stamp.

In both, a collision ends what the robots can do until the next reset (their bumpers stay
set), as a delivery does (the box stays in the goal region).
"""

from __future__ import annotations

import logging
import math
import time

import rclpy
from geometry_msgs.msg import PoseArray, Twist
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

from world.arena import (
    COLLISION,
    ROBOT_RADIUS,
    Arena,
    ArenaLayout,
)
from world.base import Start
from world.ros2 import contract as c
from world.ros2.contract import Topics
from world.ros2.observe import in_goal

log = logging.getLogger("wolfpack.ros2.sim")

CLOCKS = ("real", "sync")
WATCHDOG = 0.5  # seconds without a command before a robot stops (real time)
CONTACT_MM = 1.0  # what counts as touching when a step ended in a collision
MARKERS_EVERY = 1.0  # seconds between the room's markers (the box moves) in real time
FOREVER = 1 << 62  # the sim's episodes never hit a step limit: the world counts steps


def _polygon_gap(px: float, py: float, poly) -> float:
    """Distance from (px, py) to a convex polygon (0 inside)."""
    inside, best = True, math.inf
    n = len(poly)
    area = sum(poly[k][0] * poly[(k + 1) % n][1] - poly[(k + 1) % n][0] * poly[k][1]
               for k in range(n))  # fmt: skip
    for k in range(n):
        (x0, y0), (x1, y1) = poly[k], poly[(k + 1) % n]
        ex, ey = x1 - x0, y1 - y0
        cross = ex * (py - y0) - ey * (px - x0)
        if (cross < 0) == (area > 0):
            inside = False
        t = max(0.0, min(1.0, ((px - x0) * ex + (py - y0) * ey) / (ex * ex + ey * ey)))
        best = min(best, math.hypot(px - (x0 + t * ex), py - (y0 + t * ey)))
    return 0.0 if inside else best


def bumpers(layout: ArenaLayout, poses, box, held, eps: float = CONTACT_MM) -> list[bool]:
    """After a step that ended in a collision: which robots touch a wall, an obstacle or
    another robot, or hold the box while it touches a wall or an obstacle (every robot if
    none can be told apart)."""
    r, w, h = ROBOT_RADIUS, layout.width, layout.height
    out = []
    for i, (x, y, _) in enumerate(poses):
        near = min(x, w - x, y, h - y) - r <= eps
        near = near or any(_polygon_gap(x, y, p) - r <= eps for p in layout.obstacles)
        near = near or any(
            math.hypot(x - ox, y - oy) - 2 * r <= eps
            for j, (ox, oy, _) in enumerate(poses)
            if j != i
        )
        out.append(near)
    if all(held):
        bx, by, yaw = box
        tx0, tx1, ty0, ty1 = layout.target
        hw, hh = (tx1 - tx0) / 2, (ty1 - ty0) / 2
        cs, sn = math.cos(yaw), math.sin(yaw)
        corners = [(bx + cs * u - sn * v, by + sn * u + cs * v)
                   for u, v in ((-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh))]  # fmt: skip
        hit = any(min(x, w - x, y, h - y) <= eps for x, y in corners) or any(
            _polygon_gap(x, y, p) <= eps for x, y in corners for p in layout.obstacles
        )
        if hit:
            out = [True] * len(out)
    return out if any(out) else [True] * len(out)


class ArenaSim(Node):
    """The node (see the module docstring); ``start``: where the robots begin."""

    def __init__(
        self,
        layout: ArenaLayout,
        n_agents: int = 2,
        *,
        clock: str = "real",
        start: Start | None = None,
        substeps: int = 5,
        topics: Topics | None = None,
        watchdog: float = WATCHDOG,
        node_name: str = "wolfpack_arena_sim",
    ) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, not {clock!r}")
        super().__init__(node_name)
        topics = topics or Topics()
        self.layout, self.n, self.clock_mode, self.topics = layout, n_agents, clock, topics
        self.sync = clock == "sync"
        self.substeps = substeps if self.sync else 1  # real time: one physics step a tick
        self.arena = Arena(layout, n_agents, FOREVER, starts="random", substeps=self.substeps)
        self.period_ns = round(c.action_period(self.substeps) * c.NS_PER_S)
        self.watchdog = watchdog
        self.start = start if start is not None else self.arena.test_starts()[0]
        self.steps = 0
        self.resets = 0
        self.sim_ns = 0
        self._twist: list[tuple[float, float]] = [c.ZERO_TWIST] * n_agents
        self._twist_at = [0.0] * n_agents
        self._pending: list[tuple[float, float] | None] = [None] * n_agents
        self._bumped = [False] * n_agents
        self._markers_at = 0.0
        # synchronous mode: seconds from a step's last reading out to the next step's last
        # command in (the world, the agents and the bus in between)
        self.latencies: list[float] = []
        self._published_at: float | None = None
        rq = c.QOS["readings"]
        kinds = {topics.odom_of(i): c.Odometry for i in range(n_agents)}
        for i in range(n_agents):
            kinds.update({topics.sonar_of(i, k): c.Range for k in range(c.SONARS)})
            kinds[topics.grasp_of(i)] = kinds[topics.bumper_of(i)] = c.Bool
        kinds[topics.box] = c.PoseStamped
        self._pubs = {
            topic: self.create_publisher(kind, topic, rq) for topic, kind in kinds.items()
        }
        self._markers = self.create_publisher(c.MarkerArray, topics.markers, c.QOS["markers"])
        self._clock_pub = (
            self.create_publisher(c.Clock, topics.clock, c.QOS["clock"]) if self.sync else None
        )
        for i in range(n_agents):
            self.create_subscription(
                Twist, topics.cmd_vel_of(i), lambda msg, i=i: self._on_cmd(i, msg), c.QOS["cmd_vel"]
            )
        self.create_subscription(PoseArray, topics.reset, self._on_reset, c.QOS["reset"])
        self._place(self.start)
        if self._clock_pub is not None:  # latched: the sim's time for a world that joins
            self._clock_pub.publish(c.clock(c.stamp(0)))
        if not self.sync:
            self.create_timer(c.action_period(1), self._tick)

    # -- time ---------------------------------------------------------------------------------
    def _now(self):
        if self.sync:
            return c.stamp(self.sim_ns)
        return self.get_clock().now().to_msg()

    # -- commands -----------------------------------------------------------------------------
    def _on_cmd(self, i: int, msg: Twist) -> None:
        v, w = msg.linear.x, msg.angular.z
        if not (math.isfinite(v) and math.isfinite(w)):
            log.warning("%s: NaN or inf in a Twist; the robot stops", self.topics.cmd_vel_of(i))
            v, w = c.ZERO_TWIST
        if self.sync:
            if self._pending[i] is not None:
                log.warning("%s: a second command before the step; the newest counts",
                            self.topics.cmd_vel_of(i))  # fmt: skip
            self._pending[i] = (v, w)
            if all(p is not None for p in self._pending):
                if self._published_at is not None:
                    self.latencies.append(time.perf_counter() - self._published_at)
                twists, self._pending = self._pending, [None] * self.n
                self._advance(twists)
        else:
            self._twist[i] = (v, w)
            self._twist_at[i] = time.monotonic()

    def _tick(self) -> None:
        now = time.monotonic()
        twists = [tw if now - at <= self.watchdog else c.ZERO_TWIST
                  for tw, at in zip(self._twist, self._twist_at, strict=True)]  # fmt: skip
        self._advance(twists)

    def _advance(self, twists: list[tuple[float, float]]) -> None:
        """One step of physics under ``twists`` (m/s, rad/s), then the readings."""
        arena = self.arena
        if not arena.done:
            actions = [c.action_of_twist(v, w, self.substeps) for v, w in twists]
            if self.sync and all(a is not None for a in actions):
                arena.step(actions)  # the arena's own actions, exactly
            else:
                arena.drive([(c.mm(v), w) for v, w in twists])
            if arena.outcome == COLLISION:
                frame = arena.frame()
                box = frame["box"]
                self._bumped = bumpers(self.layout, arena.poses(),
                                       (box[0], box[1], math.radians(box[2])),
                                       frame["grasps"])  # fmt: skip
        self.steps += 1
        self.sim_ns += self.period_ns
        self._publish(twists)

    def _on_reset(self, msg: PoseArray) -> None:
        start = c.start_of(msg)
        if len(start) != self.n:
            log.warning("%s: a start needs %d poses, got %d; ignored", self.topics.reset,
                        self.n, len(start))  # fmt: skip
            return
        try:
            self._place(start)
        except ValueError as exc:
            log.warning("%s: %s; ignored", self.topics.reset, exc)
            return
        self.resets += 1
        if self.sync:
            self._pending = [None] * self.n
            self.sim_ns += self.period_ns
        self._publish([c.ZERO_TWIST] * self.n, markers=True)

    def _place(self, start: Start) -> None:
        self.arena.reset(start)
        self._bumped = [False] * self.n
        self._twist = [c.ZERO_TWIST] * self.n
        self._twist_at = [0.0] * self.n

    # -- readings -----------------------------------------------------------------------------
    def _publish(self, twists, markers: bool = False) -> None:
        t = self._now()
        frame = self.arena.frame()
        moving = twists if not self.arena.done else None
        pubs = self._pubs
        for topic, msg in c.frame_messages(self.topics, t, frame, self._bumped, moving):
            pubs[topic].publish(msg)
        bx, by, bdeg = frame["box"]
        if self._clock_pub is not None:
            self._clock_pub.publish(c.clock(t))
        self._published_at = time.perf_counter()
        wall = time.monotonic()
        due = not self.sync and wall - self._markers_at > MARKERS_EVERY
        if markers or self.steps == 0 or due:
            self._markers_at = wall
            self._markers.publish(c.markers(t, self.arena.scene(), (bx, by, math.radians(bdeg))))

    def delivered(self) -> bool:
        bx, by, _ = self.arena.frame()["box"]
        return all(self.arena.frame()["grasps"]) and in_goal(bx, by, self.layout.goal)


def run_sim(sim_args: dict, stats: str | None = None) -> int:
    """Run an :class:`ArenaSim` until SIGINT or SIGTERM (rclpy's handlers end the spin: the
    events executor, one ``spin_once`` at a time, its own ``spin`` delivered nothing here);
    ``stats``: a JSON file for its steps, resets and reading-to-command latencies."""
    rclpy.init()
    sim = ArenaSim(**sim_args)
    executor = EventsExecutor()
    executor.add_node(sim)
    log.info(
        "arena sim: %d robots (%s), %s clock, domain %s; start %s",
        sim.n, ", ".join(sim.topics.ns(i) for i in range(sim.n)), sim.clock_mode,
        _domain(), [list(p) for p in sim.start],
    )  # fmt: skip
    sim._publish([c.ZERO_TWIST] * sim.n, markers=True)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        lat = sorted(sim.latencies)
        pct = {q: round(lat[min(len(lat) - 1, int(q / 100 * len(lat)))] * 1e6, 1) if lat else None
               for q in (50, 99)}  # fmt: skip
        log.info("arena sim: %d steps, %d resets; last reading to next command p50 %s us, "
                 "p99 %s us", sim.steps, sim.resets, pct[50], pct[99])  # fmt: skip
        if stats is not None:
            import json

            with open(stats, "w") as f:
                json.dump(
                    {
                        "steps": sim.steps,
                        "resets": sim.resets,
                        "latency_us": {"p50": pct[50], "p99": pct[99], "n": len(lat)},
                    },
                    f,
                )
        executor.shutdown()
        sim.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


def _domain() -> str:
    import os

    return os.environ.get("ROS_DOMAIN_ID", "0")
