"""``wolfpack ros2 bridge``: a run on the bus republished on ROS 2 while it trains or evaluates
(on the built-in arena or on ROS 2 robots), and optionally written to a rosbag2 directory.

A shell like :mod:`viewer.bridge`: it takes ``world/states`` (batched, published with
congestion control DROP: a slow bridge loses states, it never slows the run) into a bounded
ring, ``world/info`` and ``world/scene`` by query, and turns every state of the arena into the
messages of :mod:`world.ros2.contract` (the sim's topics, types and frames), stamped with the
run's own time: tick x the action period (0.2 s), also published on ``/clock`` (tools set
``use_sim_time``).  The room goes out as a latched MarkerArray.  A state does not say which
robot collided: at a collision (terminated, not delivered) every bumper is set.
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from bus.codec import MessageError
from bus.drops import DropCounter
from bus.keys import Keys
from bus.run import Scene, StateBatch, WorldInfo
from bus.session import config_from_args, open_session, payload_bytes, query_one

log = logging.getLogger("wolfpack.ros2.bridge")

STATE_RING = 256
GRACE = 1.0  # seconds the bridge waits for states in flight once the world has left


class Ros2Bridge:
    """Republish run ``keys`` on ROS 2 through ``node`` (and into ``bag``, a
    :class:`world.ros2.bag.BagWriter`) until the world leaves or ``stop`` is set."""

    def __init__(self, session: zenoh.Session, keys: Keys, node, *, topics=None, bag=None,
                 ident: str = "ros2", join_timeout: float = 120.0) -> None:  # fmt: skip
        from world.ros2.contract import Topics

        self.session, self.keys, self.node, self.bag = session, keys, node, bag
        self.topics = topics or Topics()
        self.ident, self.join_timeout = ident, join_timeout
        self.drops = DropCounter(log)
        self.states = 0
        self._pubs: dict[str, object] = {}
        self._seen = threading.Event()
        self._gone = threading.Event()
        self.period_ns = 0

    def _on_world_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._seen.set()
            self._gone.clear()
        elif self._seen.is_set():
            self._gone.set()

    def _emit(self, topic: str, msg, stamp_ns: int, qos=None) -> None:
        from world.ros2 import contract as c

        pub = self._pubs.get(topic)
        if pub is None:
            pub = self._pubs[topic] = self.node.create_publisher(
                type(msg), topic, qos or c.QOS["readings"]
            )
        pub.publish(msg)
        if self.bag is not None:
            self.bag.write(topic, msg, stamp_ns)

    def run(self, stop: threading.Event) -> int:
        from world.arena import DT
        from world.ros2 import contract as c

        s, k = self.session, self.keys
        states = s.declare_subscriber(k.world_states, zenoh.handlers.RingChannel(STATE_RING))
        s.liveliness().declare_subscriber(k.alive_role("world"), self._on_world_alive,
                                          history=True)  # fmt: skip
        token = s.liveliness().declare_token(k.alive("viewer", self.ident))
        try:
            info = query_one(s, k.world_info, WorldInfo.decode, timeout=self.join_timeout)
            scene = query_one(s, k.world_scene, Scene.decode, timeout=10.0)
            if scene.world != "arena":
                raise ValueError(f"the ROS 2 bridge carries the arena, not a {scene.world!r} world")
            substeps = info.spec.get("world", {}).get("substeps", 5)
            self.period_ns = round(substeps * DT * c.NS_PER_S)
            self._emit(self.topics.markers, c.markers(c.stamp(0), scene.scene), 0,
                       c.QOS["markers"])  # fmt: skip
            where = f"bag {self.bag.path}" if self.bag else "no bag"
            log.info("ros2 bridge %s: run %s (%d agents) on ROS 2, %s", self.ident, info.run,
                     len(info.agents), where)  # fmt: skip
            gone_at = None
            while not stop.is_set():
                sample = states.try_recv()
                if sample is None:
                    if self._gone.is_set():
                        gone_at = gone_at or time.monotonic()
                        if time.monotonic() - gone_at > GRACE:
                            break
                    stop.wait(0.02)
                    continue
                self._take(bytes(payload_bytes(sample)), scene.scene, c)
        finally:
            token.undeclare()
        log.info("ros2 bridge %s: %d states republished, drops %s", self.ident, self.states,
                 self.drops.as_dict() or 0)  # fmt: skip
        return self.states

    def _take(self, payload: bytes, scene: dict, c) -> None:
        try:
            records = StateBatch.decode(payload).records
        except MessageError as exc:
            self.drops.drop("states", exc.reason, exc)
            return
        from world.ros2.observe import in_goal

        for st in records:
            if st.world != "arena":
                self.drops.drop("states", "kind", st.world)
                continue
            ns = st.tick * self.period_ns
            t = c.stamp(ns)
            frame = st.frame
            try:
                bx, by, _ = frame["box"]
                delivered = all(frame["grasps"]) and in_goal(bx, by, scene["goal"])
                crashed = st.terminated and not delivered
                msgs = c.frame_messages(self.topics, t, frame, [crashed] * len(frame["robots"]))
            except (KeyError, TypeError, ValueError) as exc:
                self.drops.drop("states", "field", exc)
                continue
            for topic, msg in msgs:
                self._emit(topic, msg, ns)
            self._emit(self.topics.clock, c.clock(t), ns, c.QOS["clock"])
            self.states += 1


def run_bridge(args) -> int:
    """``wolfpack ros2 bridge`` (:mod:`deploy.commands.ros2`): SIGTERM or Ctrl-C end it."""
    import signal

    from world.ros2.contract import Topics
    from world.ros2.link import ensure_init

    ensure_init()
    import rclpy

    node = rclpy.create_node(f"wolfpack_bridge_{args.id}")
    bag = None
    if args.bag is not None:
        from world.ros2.bag import BagWriter

        bag = BagWriter(args.bag)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        with open_session(config_from_args(args)) as session:
            bridge = Ros2Bridge(session, Keys(args.run), node, topics=Topics(args.namespace),
                                bag=bag, ident=args.id, join_timeout=args.join_timeout)  # fmt: skip
            bridge.run(stop)
    finally:
        if bag is not None:
            bag.close()
            log.info("ros2 bridge: %d messages in %s", bag.messages, bag.path)
        node.destroy_node()
    return 0
