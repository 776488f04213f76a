"""The world's one rclpy node: the robots' commands out, each step's readings in.

A step's readings are one message on every reading topic of :meth:`Topics.readings` plus
each robot's grasp and bumper flags.  The stamped ones (odometry, ranges, the box) must all
carry one stamp, later than the last step taken (and, in real time, no earlier than the
moment the command ended); older messages are stale and dropped (counted).  In synchronous
mode every command round and every reset moves the sim's time one action period on, so the
world knows each step's stamp: the last one plus a period for every round it sent since
(zero Twists after a fault are a round too).  The flags have no header (std_msgs/Bool): in
synchronous mode the sim publishes exactly one of each per round, so the world passes over
one of each for every round it did not read, and takes the next; in real time the newest
counts.

The caller's thread spins the node (rclpy's events executor, one ``spin_once`` at a time:
1.4x the steps per second of the default executor spinning in a thread of its own, measured;
the events executor's own ``spin`` delivered nothing here) until the step is complete; the
callbacks only append to a queue per topic.  A topic with nothing for ``timeout`` seconds is
a :class:`ReadingError` naming it.  Every
exit of the process (normal, an exception, SIGTERM through ``wolfpack``'s handler) sends each
robot a zero Twist first (``atexit``); a world that is not shut down cleanly (SIGKILL) leaves
that to the robot's own command watchdog (the sim's stops a robot after 0.5 s).
"""

from __future__ import annotations

import atexit
import logging
import os
import time
from collections import Counter, deque
from typing import ClassVar

import rclpy
from geometry_msgs.msg import PoseArray, Twist
from rclpy.experimental import EventsExecutor
from rclpy.signals import SignalHandlerOptions

from world.ros2 import contract as c
from world.ros2.contract import ReadingError, Topics
from world.ros2.observe import RobotReading, StepReadings

log = logging.getLogger("wolfpack.ros2")

GRAPH_TIMEOUT = 30.0  # seconds for the robots' topics to be matched at first


def ensure_init() -> None:
    """rclpy initialised once per process, without its signal handlers (the process's own
    handle SIGINT/SIGTERM, and the zero Twists go out before rclpy shuts down)."""
    if not rclpy.ok():
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        atexit.register(_shutdown)


def _shutdown() -> None:
    for link in list(Link.open_links):
        link.close()
    if rclpy.ok():
        rclpy.shutdown()


class Link:
    """Commands to and readings from ``n_agents`` robots named by ``topics``; ``width`` and
    ``height`` (mm) bound the poses it accepts; ``sync``: the robots' clock is the sim's
    (readings taken as one per step per topic)."""

    open_links: ClassVar[set[Link]] = set()
    _count = 0

    def __init__(self, topics: Topics, n_agents: int, width: float, height: float, *,
                 sync: bool, timeout: float, period_ns: int) -> None:  # fmt: skip
        ensure_init()
        Link._count += 1
        self.topics, self.n, self.sync, self.timeout = topics, n_agents, sync, timeout
        self.width, self.height = width, height
        self.faults: Counter = Counter()  # (topic, reason) -> count
        self.stale = 0
        self.node = rclpy.create_node(f"wolfpack_world_{os.getpid()}_{Link._count}")
        self.executor = EventsExecutor()
        self.executor.add_node(self.node)
        self.last_stamp = -1
        self.period_ns = period_ns  # sync: what every command round or reset adds to sim time
        self._extra = 0  # sync: rounds sent and not read since the last step read
        self._target = 0
        t, rq = topics, c.QOS["readings"]
        self._cmd = [self.node.create_publisher(Twist, t.cmd_vel_of(i), c.QOS["cmd_vel"])
                     for i in range(n_agents)]  # fmt: skip
        self._reset = self.node.create_publisher(PoseArray, t.reset, c.QOS["reset"])
        self._q: dict[str, deque] = {}
        self._subs = []
        for i in range(n_agents):
            self._listen(c.Odometry, t.odom_of(i), rq)
            for k in range(c.SONARS):
                self._listen(c.Range, t.sonar_of(i, k), rq)
            self._listen(c.Bool, t.grasp_of(i), rq)
            self._listen(c.Bool, t.bumper_of(i), rq)
        self._listen(c.PoseStamped, t.box, rq)
        self.clock_ns: int | None = None  # sync: the sim's time, latched on /clock
        if sync:
            self._subs.append(self.node.create_subscription(
                c.Clock, t.clock, self._on_clock, c.QOS["clock"]))  # fmt: skip
        self.stamped = [t.odom_of(i) for i in range(n_agents)]
        self.stamped += [t.sonar_of(i, k) for i in range(n_agents) for k in range(c.SONARS)]
        self.stamped.append(t.box)
        self.flags = [x for i in range(n_agents) for x in (t.grasp_of(i), t.bumper_of(i))]
        self._skip = dict.fromkeys(self.flags, 0)
        self._matched = False
        self.users = 0  # the worlds that play on these robots (world.ros2.world)
        self.owner = None  # the one that placed or moved them last
        Link.open_links.add(self)

    def _listen(self, kind, topic: str, qos) -> None:
        q: deque = deque(maxlen=1000)  # real time: what arrives between steps, bounded
        self._q[topic] = q

        def on_message(msg) -> None:
            q.append(msg)

        self._subs.append(self.node.create_subscription(kind, topic, on_message, qos))

    def _on_clock(self, msg) -> None:
        self.clock_ns = c.stamp_ns(msg.clock)

    # -- graph ---------------------------------------------------------------------------------
    def wait_for_robots(self, timeout: float = GRAPH_TIMEOUT) -> None:
        """Until every reading topic has a publisher and every command topic a subscriber
        (a message sent before that would be lost); RuntimeError naming what is missing."""
        if self._matched:
            return
        deadline = time.monotonic() + timeout
        while True:
            missing = [s.topic_name for s in self._subs if s.get_publisher_count() == 0]
            missing += [p.topic_name for p in (*self._cmd, self._reset)
                        if p.get_subscription_count() == 0]  # fmt: skip
            if self.sync and self.clock_ns is None and not missing:
                missing = [self.topics.clock]  # the sim's time, before the first reset
            if not missing:
                self._matched = True
                return
            many = [s.topic_name for s in self._subs if s.get_publisher_count() > 1]
            if many:
                raise ReadingError(many[0], "publishers", f"{len(many)} reading topics have "
                                   "more than one publisher (two robots or sims on one "
                                   "ROS_DOMAIN_ID?)")  # fmt: skip
            if time.monotonic() > deadline:
                raise ReadingError(
                    missing[0], "silent",
                    f"no robot on {len(missing)} topics after {timeout:g}s (ROS_DOMAIN_ID "
                    f"{os.environ.get('ROS_DOMAIN_ID', '0')}; is the robot or "
                    f"`wolfpack ros2 sim` up?): {', '.join(missing[:4])}"
                    + (" ..." if len(missing) > 4 else ""),
                )  # fmt: skip
            self.executor.spin_once(timeout_sec=0.05)

    # -- commands ------------------------------------------------------------------------------
    def command(self, twists) -> None:
        """Each robot's velocity (m/s, rad/s)."""
        for pub, (v, w) in zip(self._cmd, twists, strict=True):
            pub.publish(c.twist(v, w))

    def stop(self) -> None:
        """A zero Twist to every robot (best effort: never raises).  In synchronous mode
        that is a command round like any other: the sim stands one period."""
        try:
            if rclpy.ok():
                for pub in self._cmd:
                    pub.publish(c.twist(0.0, 0.0))
                if self.sync:
                    self._extra += 1
        except Exception as exc:  # on the way out: report, go on
            log.warning("could not send the robots a zero Twist: %s", exc)

    def reset(self, start) -> None:
        self._reset.publish(c.start_poses(c.stamp(0), start))

    def drain(self) -> None:
        """Forget what arrived and was not taken (before every command: in synchronous mode
        nothing is left but what a failed step left; in real time, older readings)."""
        for q in self._q.values():
            q.clear()

    # -- readings ------------------------------------------------------------------------------
    def first_reset(self, start, not_before: int = 0) -> StepReadings:
        """The first reset of this link, sent again each second until a whole step of
        readings comes back: a robot that has just discovered this node may not yet deliver
        to it (DDS discovery is matched on each side on its own), and what it sent before
        that is lost to this node."""
        deadline = time.monotonic() + self.timeout
        if self.sync:  # the reset's readings are stamped after the sim's time now, not before
            self.executor.spin_once(timeout_sec=0)
            not_before = max(not_before, self.clock_ns + 1)
        while True:
            self.drain()
            self.reset(start)
            left = deadline - time.monotonic()
            try:
                return self.readings(not_before, timeout=min(1.0, max(left, 0.1)), count=False)
            except ReadingError as exc:
                if exc.reason != "silent" or time.monotonic() >= deadline:
                    raise self._fault(exc) from None

    def readings(self, not_before: int = 0, *, timeout: float | None = None,
                 count: bool = True) -> StepReadings:  # fmt: skip
        """The next step's readings (see the module docstring), validated; ``count``:
        count a step that does not come as a fault."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        if self.sync and self.last_stamp >= 0:
            # every command round and reset moves the sim one period on: this step's stamp
            # is known, and each round the world sent but never read (zero Twists after a
            # fault, a step that timed out) left one message on every topic to pass over
            self._target = self.last_stamp + self.period_ns * (1 + self._extra)
            for t in self.flags:
                self._skip[t] += self._extra
            self._extra = 0
        while True:
            got = self._take(not_before)
            if got is not None:
                return got
            left = deadline - time.monotonic()
            if left > 0:
                self.executor.spin_once(timeout_sec=min(left, 0.5))
                continue
            if left <= 0:
                topic = next((t for t in (*self.stamped, *self.flags) if not self._q[t]),
                             self.stamped[0])  # fmt: skip
                if self.sync and self.last_stamp >= 0:
                    self._extra += 1  # the round happened, or the sim is gone
                waited = self.timeout if timeout is None else timeout
                exc = ReadingError(topic, "silent", f"no reading for {waited:g}s (the robot "
                                   "or its sensor is gone, or the sim died)")  # fmt: skip
                raise self._fault(exc) if count else exc

    def _fault(self, exc: ReadingError) -> ReadingError:
        self.faults[(exc.topic, exc.reason)] += 1
        return exc

    def _take(self, not_before: int) -> StepReadings | None:
        qs, floor = self._q, max(self.last_stamp + 1, not_before)
        if self.sync and self.last_stamp >= 0:
            return self._take_sync(self._target)
        target = None
        for topic in self.stamped:
            q = qs[topic]
            while q and c.stamp_ns(q[0].header.stamp) < floor:
                q.popleft()
                self.stale += 1
            if not q:
                return None
            s = c.stamp_ns(q[0].header.stamp)
            target = s if target is None else max(target, s)
        for topic in self.stamped:  # a newer head elsewhere: this one's older ones are stale
            q = qs[topic]
            while q and c.stamp_ns(q[0].header.stamp) < target:
                q.popleft()
                self.stale += 1
            if not q or c.stamp_ns(q[0].header.stamp) != target:
                return None
        if any(not qs[t] for t in self.flags):
            return None
        msgs = {t: qs[t].popleft() for t in self.stamped}
        if self.sync:
            flags = {t: qs[t].popleft().data for t in self.flags}
        else:
            flags = {t: qs[t][-1].data for t in self.flags}
            for t in self.flags:
                qs[t].clear()
        self.last_stamp = target
        return self._parse(target, msgs, flags)

    def _take_sync(self, target: int) -> StepReadings | None:
        """Synchronous mode: the set stamped ``target``, older ones passed over (the flags:
        as many of each as rounds were passed over)."""
        qs = self._q
        for topic in self.stamped:
            q = qs[topic]
            while q and c.stamp_ns(q[0].header.stamp) < target:
                q.popleft()
                self.stale += 1
            if not q:
                return None
            if c.stamp_ns(q[0].header.stamp) != target:
                raise self._fault(ReadingError(
                    topic, "stale", f"a reading stamped {c.stamp_ns(q[0].header.stamp)} ns, "
                    f"not this step's {target} ns: does another world drive these robots, or "
                    "does the sim's period differ from the world's substeps?"))  # fmt: skip
        skip = self._skip
        for t in self.flags:
            q = qs[t]
            while skip[t] and q:
                q.popleft()
                skip[t] -= 1
            if skip[t] or not q:
                return None
        msgs = {t: qs[t].popleft() for t in self.stamped}
        flags = {t: qs[t].popleft().data for t in self.flags}
        self.last_stamp = target
        return self._parse(target, msgs, flags)

    def _parse(self, stamp: int, msgs: dict, flags: dict) -> StepReadings:
        t, w, h = self.topics, self.width, self.height
        try:
            robots = []
            for i in range(self.n):
                topic = t.odom_of(i)
                odom = msgs[topic]
                if odom.header.frame_id != t.odom_frame(i):
                    got, want = odom.header.frame_id, t.odom_frame(i)
                    raise ReadingError(topic, "frame", f"odometry in frame {got!r}, not {want!r}")
                x, y, yaw = c.pose_mm(odom.pose.pose, topic, w, h)
                ranges = tuple(c.range_mm(msgs[t.sonar_of(i, k)], t.sonar_of(i, k))
                               for k in range(c.SONARS))  # fmt: skip
                robots.append(RobotReading(ranges, x, y, yaw, flags[t.grasp_of(i)],
                                           flags[t.bumper_of(i)]))  # fmt: skip
            box = msgs[t.box]
            if box.header.frame_id != c.MAP_FRAME:
                raise ReadingError(t.box, "frame", f"box pose in frame {box.header.frame_id!r}")
            return StepReadings(stamp, tuple(robots), c.pose_mm(box.pose, t.box, w, h))
        except ReadingError as exc:
            raise self._fault(exc) from None

    @property
    def open(self) -> bool:
        return self in Link.open_links

    def close(self) -> None:
        if self not in Link.open_links:
            return
        Link.open_links.discard(self)
        self.stop()
        try:
            time.sleep(0.05)  # let the zero Twists go out
            self.executor.shutdown()
            self.node.destroy_node()
        except Exception as exc:  # closing anyway
            log.debug("closing the ROS 2 node: %s", exc)
