"""The ROS 2 edge without ROS 2 traffic: the contract's units and conversions, eq. 25 from
readings against the built-in arena (float32 ranges included), the world config of kind
``ros2``, reading validation, the sim's bumpers and rosbag2 files read back.  Multi-process
tests over DDS are in tests/test_ros2_robots.py."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from world.arena import FORWARD, STAND, TURN_CCW, TURN_CW, Arena, load_arena
from world.config import WorldConfig
from world.ros2 import contract as c
from world.ros2.observe import RobotReading, StepReadings, observations, rows
from world.shaping import arena_potential

LAYOUT = load_arena("paper")
STEPS = 3000  # in this test; 10,000 measured (see the test)


def readings_of(arena: Arena, stamp: int = 0, *, wire: bool = True) -> StepReadings:
    """What a robot's messages carry of ``arena``'s state, converted as the world converts
    them: with ``wire``, each value through the message field it travels in (float32 range,
    metres, a quaternion), as the sim publishes and the world reads."""
    frame = arena.frame()
    topics = c.Topics()
    t = c.stamp(stamp)
    msgs = dict(c.frame_messages(topics, t, frame, [False] * arena.n_agents))
    robots = []
    for i in range(arena.n_agents):
        ranges = []
        for k in range(c.SONARS):
            msg = msgs[topics.sonar_of(i, k)]
            if wire:  # the field is float32 on the wire
                msg.range = float(np.float32(msg.range))
            ranges.append(c.range_mm(msg, topics.sonar_of(i, k)))
        odom = msgs[topics.odom_of(i)]
        x, y, yaw = c.pose_mm(odom.pose.pose, topics.odom_of(i), LAYOUT.width, LAYOUT.height)
        robots.append(RobotReading(tuple(ranges), x, y, yaw, msgs[topics.grasp_of(i)].data, False))
    box = c.pose_mm(msgs[topics.box].pose, topics.box, LAYOUT.width, LAYOUT.height)
    return StepReadings(stamp, tuple(robots), box)


def test_units_and_frames_are_rep_103_and_105():
    assert c.m(1500.0) == 1.5 and c.mm(0.25) == 250.0
    for yaw in (0.0, 0.3, -2.9, math.pi / 2, 3.1):
        q = c.quaternion(yaw)
        assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0)
        assert math.isclose(c.yaw_of(q), yaw, abs_tol=1e-12)
    t = c.Topics()
    assert t.cmd_vel_of(1) == "/robot_1/cmd_vel" and t.sonar_of(0, 4) == "/robot_0/sonar_4"
    assert t.odom_frame(0) == "robot_0/odom" and t.base_frame(0) == "robot_0/base_link"
    assert c.stamp_ns(c.stamp(12_345_678_901)) == 12_345_678_901
    with pytest.raises(ValueError, match=r"\{i\}"):
        c.Topics("robot")
    with pytest.raises(ValueError, match="ROS 2 name"):
        c.Topics("9bot_{i}")


def test_actions_as_twists_are_the_arenas_speeds_and_come_back():
    # 50 mm in 5 x 40 ms: 0.25 m/s; 25 degrees in 0.2 s
    assert c.action_twist(FORWARD, 5) == (0.25, 0.0)
    assert c.action_twist(TURN_CCW, 5) == (0.0, math.radians(25) / 0.2)
    assert c.action_twist(TURN_CW, 5)[1] == -c.action_twist(TURN_CCW, 5)[1]
    assert c.action_twist(STAND, 5) == (0.0, 0.0)
    for a in range(4):
        assert c.action_of_twist(*c.action_twist(a, 5), 5) == a
    assert c.action_of_twist(0.1, 0.0, 5) is None
    with pytest.raises(ValueError):
        c.action_twist(4, 5)


def test_readings_are_validated_naming_the_topic():
    msg = c.sonar(c.Topics(), 0, 2, c.stamp(0), 120.0)
    assert math.isclose(c.range_mm(msg, "/robot_0/sonar_2"), 120.0)
    assert msg.radiation_type == msg.ULTRASOUND and msg.max_range == pytest.approx(0.3)
    msg.range = math.inf
    assert c.range_mm(msg, "t") == math.inf  # nothing in range (REP 117)
    msg.range = -math.inf
    assert c.range_mm(msg, "t") == -math.inf  # too close to measure
    msg.range = math.nan
    with pytest.raises(c.ReadingError, match="/robot_0/sonar_2: range is NaN") as exc:
        c.range_mm(msg, "/robot_0/sonar_2")
    assert exc.value.reason == "nan" and exc.value.topic == "/robot_0/sonar_2"
    msg.range = 0.5
    with pytest.raises(c.ReadingError) as exc:
        c.range_mm(msg, "t")
    assert exc.value.reason == "out-of-range"
    odom = c.odometry(c.Topics(), 0, c.stamp(0), 500.0, 700.0, 1.0)
    assert c.pose_mm(odom.pose.pose, "o", 1800, 3000) == pytest.approx((500.0, 700.0, 1.0))
    odom.pose.pose.position.x = math.nan
    with pytest.raises(c.ReadingError, match="NaN"):
        c.pose_mm(odom.pose.pose, "o", 1800, 3000)
    odom.pose.pose.position.x = 9.0  # 9 m: far outside a 1.8 m room
    with pytest.raises(c.ReadingError, match="outside the room"):
        c.pose_mm(odom.pose.pose, "o", 1800, 3000)


def test_observations_from_readings_equal_the_arenas():
    """Eq. 25 built from what the messages carry (float32 ranges, metres, quaternions) with
    the arena's binning functions, against the arena's own, on random-action steps of
    arena-learn's world.  Measured: 0 of 10,000 observations differ (``bench/ros2_speed.py``
    counts them over DDS too): a float32 range is off by at most 2e-5 mm, which changes a
    bin only within that of 100 or 300 mm; the poses travel as float64."""
    arena = Arena(LAYOUT, 2, 2000, observation="local", starts="mix", tests_share=0.25,
                  start_clearance=40.0, seed=0)  # fmt: skip
    rng = random.Random(0)
    x0, x1, y0, y1 = LAYOUT.target
    box_size = (x1 - x0, y1 - y0)
    steps = differ = episode = 0
    while steps < STEPS:
        arena.reset(episode=episode)
        episode += 1
        while not arena.done and steps < STEPS:
            res = arena.step([rng.randrange(4), rng.randrange(4)])
            steps += 1
            readings = readings_of(arena)
            r, dists = rows(readings, box_size, LAYOUT.goal)
            joint, obs = observations(r, "local")
            differ += joint != res.observation or obs != res.observations
            held = [x.grasp for x in readings.robots]
            phi = tuple(map(arena_potential, held, dists))
            assert phi == pytest.approx(arena.potentials(), abs=1e-12)
    assert differ == 0


def test_the_ros2_world_config():
    w = WorldConfig(kind="ros2", layout="paper", observation="local", starts="mix",
                    tests_share=0.25, start_clearance=40.0)  # fmt: skip
    assert (w.clock, w.max_steps, w.substeps) == ("sync", 2000, 5)
    world = w.build(0)  # connects on its first reset only
    assert world.kind == "arena" and world.n_agents == 2
    assert world.observation_space == Arena(LAYOUT, 2, observation="local").observation_space
    assert "tests" in world.evaluation_starts() and "tests-noisy" not in world.evaluation_starts()
    with pytest.raises(ValueError, match="sensor_noise applies to kind 'arena' only"):
        WorldConfig(kind="ros2", sensor_noise=1.0)
    with pytest.raises(ValueError, match="replicas"):
        WorldConfig(kind="ros2", replicas=2)
    with pytest.raises(ValueError, match="clock"):
        WorldConfig(kind="ros2", clock="fast")
    with pytest.raises(ValueError, match="ROS 2 name"):
        WorldConfig(kind="ros2", namespace="1_{i}")
    with pytest.raises(ValueError, match="applies to kind 'ros2' only"):
        WorldConfig(kind="arena", clock="sync")


def test_bumpers_name_the_robot_that_touched():
    from world.ros2.sim import bumpers

    lay = LAYOUT
    r = 65.0
    poses = [(r + 0.5, 1000.0, 90.0), (900.0, 1500.0, 0.0)]  # robot 0 at the left wall
    assert bumpers(lay, poses, (787.5, 2422.5, 0.0), [False, False]) == [True, False]
    poses = [(500.0, 1000.0, 0.0), (500.0 + 2 * r + 0.5, 1000.0, 0.0)]  # touching each other
    assert bumpers(lay, poses, (787.5, 2422.5, 0.0), [False, False]) == [True, True]
    poses = [(500.0, 1000.0, 0.0), (1200.0, 1000.0, 0.0)]  # nothing found: every robot
    assert bumpers(lay, poses, (787.5, 2422.5, 0.0), [False, False]) == [True, True]


def test_a_bag_of_the_contracts_messages_reads_back(tmp_path):
    from rosbags.rosbag2 import Reader

    from world.ros2.bag import BagWriter

    arena = Arena(LAYOUT, 2, starts="test1")
    arena.reset()
    arena.step([FORWARD, TURN_CW])
    topics = c.Topics()
    with BagWriter(tmp_path / "bag") as bag:
        for tick in (1, 2):
            t = c.stamp(tick * 200_000_000)
            for topic, msg in c.frame_messages(topics, t, arena.frame(), [False, False]):
                bag.write(topic, msg, tick * 200_000_000)
    assert bag.messages == 2 * 17
    with pytest.raises(FileExistsError):
        BagWriter(tmp_path / "bag")
    with Reader(tmp_path / "bag") as reader:
        types = {x.topic: x.msgtype for x in reader.connections}
        assert types["/robot_0/odom"] == "nav_msgs/msg/Odometry"
        assert types["/robot_1/sonar_3"] == "sensor_msgs/msg/Range"
        assert types["/box/pose"] == "geometry_msgs/msg/PoseStamped"
        assert types["/robot_0/grasp"] == "std_msgs/msg/Bool"
        store = bag.typestore
        seen = []
        for conn, stamp, raw in reader.messages():
            if conn.topic == "/robot_0/odom":
                msg = store.deserialize_cdr(raw, conn.msgtype)
                seen.append((stamp, msg.header.frame_id, msg.pose.pose.position.x))
    x0 = arena.poses()[0][0]
    assert seen == [(200_000_000, "robot_0/odom", pytest.approx(x0 / 1000)),
                    (400_000_000, "robot_0/odom", pytest.approx(x0 / 1000))]  # fmt: skip
