"""The arena's robots over ROS 2, real processes over Fast DDS: ``wolfpack ros2 sim``, training
and driving through ``[world] kind = "ros2"``, a plain rclpy node reading the robots, and the
faults (a silent sensor, a NaN, the sim dying mid-run).

Every test has its own ``ROS_DOMAIN_ID`` (from the process id, the xdist worker and a
counter) and keeps DDS discovery on this host (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``),
so parallel tests and other ROS 2 traffic never mix."""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import signal
import sys
import time
from pathlib import Path

import pytest

from bus.net import free_port
from storage.rundir import RunDir

from conftest import ROOT, run_wolfpack
from test_distributed import assert_same_snapshots, strip_greedy

ARENA_LEARN = ROOT / "deploy" / "specs" / "arena-learn.toml"
_domains = itertools.count()

pytestmark = pytest.mark.multiprocess


def ros_domain(monkeypatch) -> int:
    """A domain of this test alone (1..230: Fast DDS's ports fit), set for its children."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or "0"
    domain = 1 + (os.getpid() * 37 + int(worker) * 11 + next(_domains)) % 230
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain


def small_spec(tmp_path: Path, name: str, kind: str, *, episodes: int, max_steps: int,
               extra: str = "") -> Path:  # fmt: skip
    """arena-learn, shortened, on the built-in arena or on ROS 2 robots."""
    text = ARENA_LEARN.read_text()
    text = text.replace('kind = "arena"', f'kind = "{kind}"')
    text = text.replace("episodes = 30000", f"episodes = {episodes}")
    text = text.replace("max_steps = 2000 ", f"max_steps = {max_steps} ")
    text = text.replace("[snapshots]\nevery = 1000", "[snapshots]\nevery = 2")
    text = text.replace("[evaluation]\nevery = 1000", "[evaluation]\nevery = 0")
    text = text.replace("restarts = 3", "restarts = 0")
    if kind == "ros2":
        text = text.replace("sensor_noise = 0.0\n", "").replace("bearing_noise = 0.0\n", "")
        text = text.replace("substeps = 5\n", f"substeps = 5\n{extra}")
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def start_sim(procs, clock: str, name: str = "sim"):
    return procs.start(name, "ros2", "sim", "--clock", clock)


def tables(run: RunDir, agent: int):
    from learner.wolf_phc import WoLFPHC

    return WoLFPHC.from_snapshot(run.read_snapshot(agent))


def test_training_over_ros2_gives_the_qtables_of_the_built_in_arena(tmp_path, procs, monkeypatch):
    """Synchronous mode, arena-learn (shaped) trained by `wolfpack up` on the sim over ROS 2
    against `train --local` on the built-in arena: the same observations, episodes (steps,
    outcomes, returns), states, visits and greedy actions; Q-values equal to 1e-12, not byte
    for byte: the shaping potential is continuous in the distances, which come from poses
    in metres and quaternions, a rounding away from the arena's own millimetres (the
    unshaped run below is byte for byte)."""
    ros_domain(monkeypatch)
    start_sim(procs, "sync")
    ros = small_spec(tmp_path, "ros", "ros2", episodes=4, max_steps=120)
    arena = small_spec(tmp_path, "arena", "arena", episodes=4, max_steps=120)
    r = run_wolfpack(
        "up", "--spec", str(ros), "--run", "ros", "--runs-dir", str(tmp_path), "--listen",
        f"tcp/127.0.0.1:{free_port()}", "--no-progress", "--no-approximator", cwd=tmp_path,
        timeout=400,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    local = run_wolfpack("train", "--local", "--spec", str(arena), "--run", "local",
                         "--runs-dir", str(tmp_path), "--no-progress", cwd=tmp_path)  # fmt: skip
    assert local.returncode == 0, local.stderr
    a, b = RunDir(tmp_path / "ros"), RunDir(tmp_path / "local")
    assert strip_greedy(a.read_episodes()) == strip_greedy(b.read_episodes())
    assert sum(e["steps"] for e in a.read_episodes()) > 100
    for i in range(2):
        ta, tb = tables(a, i), tables(b, i)
        states = sorted(ta.states())
        assert states == sorted(tb.states()) and len(states) > 20
        for s in states:
            assert ta.visits(s) == tb.visits(s)
            assert ta.greedy_action(s) == tb.greedy_action(s)
            assert ta.q_values(s) == pytest.approx(tb.q_values(s), abs=1e-12, rel=0)


def test_unshaped_training_over_ros2_in_one_process_is_byte_identical(tmp_path, procs, monkeypatch):
    """`train --local` on the sim over ROS 2 (kind ros2, no shaping, with its greedy checks
    between episodes on the same robots) leaves the snapshots, episodes and greedy checks of
    `train --local` on the built-in arena, byte for byte."""
    ros_domain(monkeypatch)
    start_sim(procs, "sync")
    unshaped = 'shaping = "none"'
    for name, kind in (("ros", "ros2"), ("arena", "arena")):
        spec = small_spec(tmp_path, name, kind, episodes=4, max_steps=120)
        text = spec.read_text().replace('shaping = "potential"', unshaped)
        # a greedy check every 2 episodes: a second world of the process on the same robots
        spec.write_text(text.replace("[evaluation]\nevery = 0", "[evaluation]\nevery = 2"))
        r = run_wolfpack("train", "--local", "--spec", str(spec), "--run", name, "--runs-dir",
                         str(tmp_path), "--no-progress", cwd=tmp_path, timeout=400)  # fmt: skip
        assert r.returncode == 0, r.stderr[-3000:]
    a, b = RunDir(tmp_path / "ros"), RunDir(tmp_path / "arena")
    assert_same_snapshots(a, b)
    assert a.read_episodes() == b.read_episodes()
    assert sum("greedy_steps" in e for e in a.read_episodes()) == 2


def test_a_plain_rclpy_node_reads_the_robots_and_drives_one(tmp_path, procs, monkeypatch):
    """A node written here with rclpy alone (none of wolfpack's ROS 2 code): the sim's topics
    have the contract's types, metres, radians and REP 105 frames; a Twist of 0.2 m/s for
    about a second moves robot 0 about 0.2 m, read from its Odometry."""
    import rclpy
    from geometry_msgs.msg import PoseStamped, Twist
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Range
    from std_msgs.msg import Bool

    domain = ros_domain(monkeypatch)
    start_sim(procs, "real")
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        node = rclpy.create_node("plain_reader", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        got: dict[str, list] = {}

        def keep(topic):
            return lambda m: got.setdefault(topic, []).append(m)

        reliable = rclpy.qos.QoSProfile(depth=50)
        for topic, kind in (("/robot_0/odom", Odometry), ("/robot_1/sonar_2", Range),
                            ("/robot_0/grasp", Bool), ("/robot_0/bumper", Bool),
                            ("/box/pose", PoseStamped)):  # fmt: skip
            node.create_subscription(kind, topic, keep(topic), reliable)
        cmd = node.create_publisher(Twist, "/robot_0/cmd_vel", reliable)
        wanted = ("/robot_0/odom", "/robot_0/sonar_4", "/robot_0/cmd_vel", "/arena/markers")

        def graph():  # what discovery has seen so far (each publisher is matched on its own)
            return dict(node.get_topic_names_and_types())

        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (
            len(got) < 5 or cmd.get_subscription_count() == 0 or not set(wanted) <= set(graph())
        ):
            ex.spin_once(timeout_sec=0.1)
        assert len(got) == 5, (sorted(got), procs.log("sim"))
        types = graph()
        assert types["/robot_0/odom"] == ["nav_msgs/msg/Odometry"]
        assert types["/robot_0/sonar_4"] == ["sensor_msgs/msg/Range"]
        assert types["/robot_0/cmd_vel"] == ["geometry_msgs/msg/Twist"]
        assert types["/arena/markers"] == ["visualization_msgs/msg/MarkerArray"]
        odom = got["/robot_0/odom"][-1]
        assert (odom.header.frame_id, odom.child_frame_id) == ("robot_0/odom", "robot_0/base_link")
        # Table 2's first test: robot 0 at (337, 115) mm heading 90 degrees, in metres/radians
        p, q = odom.pose.pose.position, odom.pose.pose.orientation
        assert (p.x, p.y) == pytest.approx((0.337, 0.115), abs=1e-9)
        assert 2 * math.atan2(q.z, q.w) == pytest.approx(math.pi / 2, abs=1e-9)
        sonar = got["/robot_1/sonar_2"][-1]
        assert sonar.header.frame_id == "robot_1/sonar_2" and sonar.radiation_type == 0
        assert (sonar.min_range, sonar.max_range) == pytest.approx((0.0, 0.3))
        assert math.isinf(sonar.range) or 0.0 <= sonar.range <= 0.3
        box = got["/box/pose"][-1]
        assert box.header.frame_id == "map" and 0 < box.pose.position.x < 1.8
        y0 = odom.pose.pose.position.y
        t0 = time.monotonic()
        drive = Twist()
        drive.linear.x = 0.2  # straight ahead: +y, heading 90 degrees
        while time.monotonic() - t0 < 1.0:
            cmd.publish(drive)  # a driver's stream of commands, every 0.1 s
            ex.spin_once(timeout_sec=0.1)
        cmd.publish(Twist())
        t1 = time.monotonic()
        while time.monotonic() - t1 < 0.5:
            ex.spin_once(timeout_sec=0.05)
        moved = got["/robot_0/odom"][-1].pose.pose.position.y - y0
        # 0.2 m/s for about a second, on physics steps of 40 ms and a loaded machine's timing
        assert 0.12 < moved < 0.3, moved
        assert got["/robot_0/bumper"][-1].data is False
    finally:
        rclpy.shutdown(context=ctx)


def test_a_team_driving_ros2_robots_delivers_what_eval_delivers(tmp_path, procs, monkeypatch):
    """`wolfpack ros2 drive` on the synchronous sim: the same tests delivered, with the same
    step counts, as `wolfpack eval --starts tests` for the same tables."""
    ros_domain(monkeypatch)
    start_sim(procs, "sync")
    spec = small_spec(tmp_path, "team", "arena", episodes=6, max_steps=100)
    r = run_wolfpack("train", "--local", "--spec", str(spec), "--run", "team", "--runs-dir",
                     str(tmp_path), "--no-progress", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    common = ("--run", "team", "--runs-dir", str(tmp_path), "--method", "qtable")
    ev = run_wolfpack("eval", *common, "--starts", "tests", cwd=tmp_path)
    assert ev.returncode == 0, ev.stderr
    dr = run_wolfpack("ros2", "drive", *common, "--starts", "tests", cwd=tmp_path, timeout=300)
    assert dr.returncode == 0, dr.stdout + dr.stderr + procs.log("sim")
    built_in = json.loads((tmp_path / "team" / "eval-tests.json").read_text())["methods"][0]
    ros2 = json.loads((tmp_path / "team" / "eval-ros2-tests.json").read_text())["methods"][0]
    assert ros2["delivered_by_start"] == built_in["delivered_by_start"]
    assert ros2["steps_by_start"] == built_in["steps_by_start"]
    assert len(ros2["steps_by_start"]) == 3 and "ROS 2 robots" in dr.stdout


FAULTY_SIM = """
import sys, json, math
import rclpy
from rclpy.executors import SingleThreadedExecutor
from world.arena import load_arena
from world.ros2.sim import ArenaSim

class Faulty(ArenaSim):
    '''The sim, with a NaN on /robot_0/sonar_1 at the 4th step after the first reset and
    /robot_1/sonar_2 silent from the 4th step after the second; every Twist recorded.'''
    twists = []
    def _on_cmd(self, i, msg):
        self.twists.append([i, msg.linear.x, msg.angular.z])
        with open(sys.argv[1], "w") as f:
            json.dump(self.twists, f)
        super()._on_cmd(i, msg)
    def _publish(self, twists, markers=False):
        self._since = 0 if markers else getattr(self, "_since", 0) + 1
        real = {t: p for t, p in self._pubs.items()}
        if self._since == 4 and self.resets == 1:
            class NaN:
                def __init__(s, pub): s.pub = pub
                def publish(s, msg):
                    msg.range = math.nan
                    s.pub.publish(msg)
            self._pubs["/robot_0/sonar_1"] = NaN(real["/robot_0/sonar_1"])
        if self._since >= 4 and self.resets == 2:
            class Mute:
                def publish(s, msg): pass
            self._pubs["/robot_1/sonar_2"] = Mute()
        try:
            super()._publish(twists, markers)
        finally:
            self._pubs = real

rclpy.init()
sim = Faulty(load_arena("paper"), 2, clock="sync")
ex = SingleThreadedExecutor(); ex.add_node(sim)
try:
    ex.spin()
except BaseException:
    pass
"""


def test_a_nan_and_a_silent_sensor_stop_the_robots_naming_the_topic(tmp_path, procs, monkeypatch):
    """A reading that is NaN, then a sensor that goes silent: each a ReadingError naming its
    topic and counted, and every robot gets a zero Twist."""
    ros_domain(monkeypatch)
    twists = tmp_path / "twists.json"
    procs.start("faulty", argv=[sys.executable, "-c", FAULTY_SIM, str(twists)])
    from world.config import WorldConfig
    from world.ros2.contract import ReadingError

    world = WorldConfig(kind="ros2", starts="test1", reading_timeout=2.0).build(0)
    try:
        for fault, topic in (("nan", "/robot_0/sonar_1"), ("silent", "/robot_1/sonar_2")):
            world.reset()
            for _ in range(3):
                world.step([0, 3])
            with pytest.raises(ReadingError, match=topic) as exc:
                world.step([0, 3])
            assert exc.value.reason == fault and world.faults[(topic, fault)] == 1
            time.sleep(0.3)  # the zero Twists on their way
            last = {}
            for i, v, w in json.loads(twists.read_text()):
                last[i] = (v, w)
            assert last == {0: (0.0, 0.0), 1: (0.0, 0.0)}, last
            with pytest.raises(RuntimeError, match="finished episode"):
                world.step([0, 0])
    finally:
        world.close()


def test_the_sim_dying_mid_run_fails_up_and_keeps_the_checkpoints(tmp_path, procs, monkeypatch):
    """The sim killed while `wolfpack up` trains on it: the world names the silent topic,
    `up` exits non-zero, and every checkpoint written before is intact and readable."""
    ros_domain(monkeypatch)
    sim = start_sim(procs, "sync")
    spec = small_spec(tmp_path, "dies", "ros2", episodes=200, max_steps=60,
                      extra="reading_timeout = 2.0\n")  # fmt: skip
    up = procs.start("up", "up", "--spec", str(spec), "--run", "dies", "--runs-dir",
                     str(tmp_path), "--listen", f"tcp/127.0.0.1:{free_port()}", "--no-progress",
                     "--no-approximator")  # fmt: skip
    run = RunDir(tmp_path / "dies")
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        try:
            if max(run.read_checkpoints(), default=0) >= 4:
                break
        except (OSError, ValueError):
            pass
        assert up.poll() is None, procs.log("up")
        time.sleep(0.2)
    os.killpg(sim.pid, signal.SIGKILL)
    assert procs.wait("up", 120) != 0
    out = procs.log("up")
    assert re.search(r"(/robot_\d/\w+|/box/pose): no reading for 2s", out), out[-3000:]
    cps = run.read_checkpoints()
    assert max(cps) >= 4
    for i in range(2):
        assert run.read_snapshot(i, max(cps))


def test_up_republishes_a_run_on_the_built_in_arena_on_ros2_and_into_a_bag(tmp_path, monkeypatch):
    """`up --ros2 bag`: the bridge (a child of up) republishes the training on ROS 2 and writes
    what it publishes into runs/<run>/ros2-bag, which rosbags (not our code) reads back with
    the contract's types, frames, metres and the run's own time (tick x 0.2 s)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ros_domain(monkeypatch)
    spec = small_spec(tmp_path, "seen", "arena", episodes=3, max_steps=60)
    r = run_wolfpack(
        "up", "--spec", str(spec), "--run", "seen", "--runs-dir", str(tmp_path), "--listen",
        f"tcp/127.0.0.1:{free_port()}", "--no-progress", "--no-approximator", "--ros2", "bag",
        cwd=tmp_path, timeout=400,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "[ros2-bridge]" in r.stdout and "states republished" in r.stdout
    ticks = json.loads((tmp_path / "seen" / "world-0.stats.json").read_text())["ticks"]
    store = get_typestore(Stores.ROS2_KILTED)
    odom = []
    with Reader(tmp_path / "seen" / "ros2-bag") as reader:
        types = {x.topic: x.msgtype for x in reader.connections}
        assert types["/robot_1/odom"] == "nav_msgs/msg/Odometry"
        assert types["/robot_0/sonar_0"] == "sensor_msgs/msg/Range"
        assert types["/arena/markers"] == "visualization_msgs/msg/MarkerArray"
        assert types["/clock"] == "rosgraph_msgs/msg/Clock"
        for conn, stamp, raw in reader.messages():
            if conn.topic == "/robot_1/odom":
                odom.append((stamp, store.deserialize_cdr(raw, conn.msgtype)))
    assert 0 < len(odom) <= ticks
    for stamp, msg in odom:
        assert stamp % 200_000_000 == 0 and msg.header.frame_id == "robot_1/odom"
        assert stamp == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        p = msg.pose.pose.position
        assert 0 < p.x < 1.8 and 0 < p.y < 3.0  # metres, in the 1.8 x 3 m room
