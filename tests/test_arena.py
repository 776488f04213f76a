"""The rules of the Khepera arena (section 4.2, eq. 25), one rule a test, on hand-made rooms;
determinism within and across processes."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import random
import subprocess
import sys

import pytest

from agents.evaluate import greedy_rollout
from agents.robot import Robot
from bus.net import free_port
from deploy.local import make_robots, run_episodes
from deploy.spec import SpecError, load_spec, spec_from_dict
from learner.wolf_phc import WoLFPHC
from storage.rundir import RunDir
from world.arena import (
    COLLISION,
    DELIVERY_REWARD,
    DISTANCE_EDGES,
    DT,
    FAR_MM,
    FORWARD,
    FORWARD_MM,
    GRASP_REWARD,
    NEAR_MM,
    ROBOT_RADIUS,
    STAND,
    SUBSTEPS,
    TURN_CCW,
    TURN_CW,
    TURN_DEG,
    Arena,
    ArenaLayout,
    bearing_bin,
    distance_bin,
    load_arena,
    range_reading,
)
from world.base import DELIVERED, STEP_LIMIT

from conftest import ROOT, run_wolfpack
from test_distributed import assert_same_snapshots
from test_shaping import Recorder, assert_records_replay

R = ROBOT_RADIUS
# An empty 1.8 m room with a wide box (two robots fit below it side by side) and the goal
# 200 mm above it.
OPEN = ArenaLayout(
    name="open",
    target=(700.0, 1100.0, 1000.0, 1200.0),
    goal=(600.0, 1200.0, 1400.0, 1800.0),
    width=1800.0,
    height=1800.0,
)
# The same with an obstacle (x 1300-1500, y 300-500).
WALLED = ArenaLayout(
    name="walled",
    target=OPEN.target,
    goal=OPEN.goal,
    obstacles=(((1300.0, 300.0), (1500.0, 300.0), (1500.0, 500.0), (1300.0, 500.0)),),
    width=1800.0,
    height=1800.0,
)
FAR_AWAY = (1500.0, 1500.0, 180.0)  # a parked second robot that senses nothing near


def arena(layout=OPEN, n=2, **kw) -> Arena:
    return Arena(layout, n, kw.pop("max_steps", 200), **kw)


def robot_values(obs, i):
    return obs[8 * i : 8 * i + 8]


# -- sensing -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("gap", "reading"),
    [(5.0, 0), (NEAR_MM - 1, 0), (NEAR_MM + 1, 1), (FAR_MM - 1, 1), (FAR_MM + 1, 2), (700.0, 2)],
)
def test_front_sensor_reads_the_wall_at_its_thresholds(gap, reading):
    env = arena(WALLED)
    # facing the left wall (heading 180), rim `gap` mm from it
    obs = env.reset(((R + gap, 900.0, 180.0), FAR_AWAY))
    left, _, front, _, right = robot_values(obs, 0)[:5]
    assert front == reading
    assert (left, right) == (2, 2)  # up and down the room: nothing within 300 mm
    assert env.frame()["ranges"][0][2] == (pytest.approx(gap, abs=1e-6) if gap < FAR_MM else -1)


def test_sensors_see_a_hand_placed_obstacle_at_their_angles():
    env = arena(WALLED)
    # obstacle x 1300-1500, y 300-500; robot left of it facing up (90): the obstacle is on
    # its right (-90 degrees), 150 mm from the rim
    obs = env.reset(((1300.0 - R - 150.0, 400.0, 90.0), FAR_AWAY))
    assert robot_values(obs, 0)[:5] == (2, 2, 2, 2, 1)
    # turned to face it (heading 0): the front sensor reads it, and the +-45 rays too
    obs = env.reset(((1300.0 - R - 20.0, 400.0, 0.0), FAR_AWAY))
    assert robot_values(obs, 0)[:5] == (2, 0, 0, 0, 2)
    # 60 mm away the +-45 degree rays pass above and below its corners (y 500 and 300)
    obs = env.reset(((1300.0 - R - 60.0, 400.0, 0.0), FAR_AWAY))
    assert robot_values(obs, 0)[:5] == (2, 2, 0, 2, 2)


def test_sensors_see_other_robots_but_not_the_box():
    env = arena()
    obs = env.reset(((300.0, 500.0, 0.0), (300.0 + 2 * R + 60.0, 500.0, 180.0)))
    assert robot_values(obs, 0)[2] == 0 and robot_values(obs, 1)[2] == 0  # 60 mm apart
    # facing the box from 60 mm: the range sensors ignore it, d says it is near
    obs = env.reset(((900.0, 1000.0 - R - 60.0, 90.0), FAR_AWAY))
    values = robot_values(obs, 0)
    assert values[:5] == (2, 2, 2, 2, 2)
    assert values[5] == distance_bin(60.0) == 1 and values[6] == 4


@pytest.mark.parametrize(
    ("mm", "b"),
    [(0.0, 0), (49.9, 0), (50.0, 1), (99.9, 1), (100.0, 2), (200.0, 3), (350.0, 4),
     (500.0, 5), (750.0, 6), (1000.0, 7), (1499.9, 7), (1500.0, 8), (1e6, 8)],
)  # fmt: skip
def test_distance_bins_at_their_edges(mm, b):
    assert distance_bin(mm) == b


@pytest.mark.parametrize(
    ("deg", "b"),
    [(0.0, 4), (19.9, 4), (20.0, 5), (-20.0, 4), (-20.1, 3), (59.9, 5), (60.0, 6),
     (179.9, 8), (-180.0, 0), (180.0, 0), (-100.0, 2), (100.0, 7), (360.0, 4), (-360.0, 4)],
)  # fmt: skip
def test_bearing_bins_at_their_edges(deg, b):
    assert bearing_bin(deg) == b


def test_range_readings_at_their_edges():
    assert [range_reading(v) for v in (0.0, 99.9, 100.0, 299.9, 300.0, math.inf)] == [
        0, 0, 1, 1, 2, 2,
    ]  # fmt: skip


def _near(value: float, edges, tol: float = 1e-6) -> bool:
    return any(abs(value - e) < tol for e in edges)


def test_the_pure_sensing_functions_make_the_arenas_observations():
    """world/arena_sensing.py (no pymunk): eq. 25's 8 values made from a robot's range
    distances, its distance and bearing to the box (held: to the goal) and its grasp, all
    measured here from the frames by plane geometry, are the arena's own; and the team's
    joint and local observations and their spaces are the arena's."""
    from world.arena_sensing import (
        bearing_deg,
        goal_distance,
        observation_spaces,
        robot_values,
        team_observations,
    )

    from test_shaping import _box_gap

    lay = load_arena("paper")
    tx0, tx1, ty0, ty1 = lay.target
    env = Arena(lay, 3, 150, observation="local", start_clearance=40.0, seed=2)
    near_box = ((tx0 + 70.0, ty0 - R - 100.0, 90.0), (tx0 - R - 150.0, (ty0 + ty1) / 2, 0.0),
                (1500.0, 300.0, 45.0))  # fmt: skip
    rng = random.Random(4)
    steps = held_steps = 0
    for e in range(24):
        env.reset(near_box if e % 4 == 0 else None, episode=e)
        while not env.done:
            res = env.step([rng.choice((0, 0, 0, 1, 2)) for _ in range(3)])
            f, rows = env.frame(), []
            bx, by, _ = f["box"]
            for i, ((x, y, h), held) in enumerate(zip(f["robots"], f["grasps"], strict=True)):
                ranges = [math.inf if m < 0 else m for m in f["ranges"][i]]
                if held:
                    dist, (px, py) = goal_distance(lay.goal, bx, by), lay.goal_centre
                else:
                    dist, (px, py) = _box_gap(x, y, f["box"], (tx1 - tx0, ty1 - ty0)), (bx, by)
                bearing = bearing_deg(x, y, math.radians(h), px, py)
                got, want = robot_values(ranges, dist, bearing, held), res.observation[8 * i :][:8]
                assert got[:5] == list(want[:5]) and got[7] == want[7] == held
                assert got[5] == want[5] or _near(dist, DISTANCE_EDGES)
                assert got[6] == want[6] or _near((bearing + 20.0) % 40.0, (0.0, 40.0))
                rows.append(want)
                held_steps += held
            assert team_observations(rows, "local") == (res.observation, res.observations)
            assert team_observations(rows, "joint") == (res.observation, (res.observation,) * 3)
            steps += 1
    assert steps > 200 and held_steps > 30  # both ways of measuring d and p were checked
    assert observation_spaces(3, "local") == (env.state_space, env.observation_space)


def test_distance_and_bearing_follow_the_box_then_the_goal():
    env = arena()
    # 400 mm left of the box's left side, level with its centre, facing it
    obs = env.reset(((700.0 - R - 400.0, 1100.0, 0.0), FAR_AWAY))
    assert robot_values(obs, 0)[5:] == (distance_bin(400.0), 4, 0)
    obs = env.reset(((700.0 - R - 400.0, 1100.0, 90.0), FAR_AWAY))  # box on its right
    assert robot_values(obs, 0)[6] == bearing_bin(-90.0) == 2
    obs = env.reset(((700.0 - R - 400.0, 1100.0, -90.0), FAR_AWAY))  # box on its left
    assert robot_values(obs, 0)[6] == bearing_bin(90.0) == 6


def test_local_observation_is_own_values_and_teammates_grasp_flags():
    env = arena(observation="local")
    env.reset(((800.0, 1000.0 - R - 10.0, 90.0), (1000.0, 1000.0 - R - 10.0, 90.0)))
    res = env.step([FORWARD, STAND])  # robot 0 grasps
    joint = res.observation
    assert len(joint) == 16 and env.state_space.size == (3**5 * 9 * 9 * 2) ** 2
    assert res.observations[0] == (*robot_values(joint, 0), 0)
    assert res.observations[1] == (*robot_values(joint, 1), 1)
    assert env.observation_space.size == 3**5 * 9 * 9 * 2 * 2
    assert all(env.observation_space.index(o) >= 0 for o in res.observations)


def test_sensor_noise_changes_readings_but_not_determinism():
    noisy = [arena(sensor_noise=40.0, bearing_noise=30.0, seed=3) for _ in range(2)]
    starts = ((R + 95.0, 900.0, 180.0), FAR_AWAY)  # 5 mm below the near threshold
    seen = set()
    for e in range(40):
        a, b = (env.reset(starts, episode=e) for env in noisy)
        assert a == b
        seen.add(robot_values(a, 0)[2])
    assert seen == {0, 1}
    clean = arena()
    assert {robot_values(clean.reset(starts, episode=e), 0)[2] for e in range(5)} == {0}


# -- actions -------------------------------------------------------------------------------------
def test_actions_move_50_mm_and_turn_25_degrees():
    env = arena()
    env.reset(((300.0, 300.0, 90.0), FAR_AWAY))
    env.step([FORWARD, STAND])
    x, y, h = env.poses()[0]
    assert (x, y, h) == (pytest.approx(300.0, abs=1e-6), pytest.approx(350.0, abs=1e-6), 90.0)
    env.step([TURN_CW, STAND])
    assert env.poses()[0][2] == pytest.approx(65.0, abs=1e-6)
    env.step([TURN_CCW, STAND])
    env.step([TURN_CCW, STAND])
    assert env.poses()[0][2] == pytest.approx(115.0, abs=1e-6)
    before = env.poses()
    env.step([STAND, STAND])
    assert env.poses() == before
    assert env.poses()[1] == pytest.approx(FAR_AWAY)


def test_drive_moves_as_the_actions_do_given_their_velocities_and_obeys_the_rules():
    """Arena.drive (velocity commands, the ROS 2 sim's) is step's physics: each action's own
    twist gives step's results and poses, step by step to the end of random walks."""
    speed, omega = FORWARD_MM / (SUBSTEPS * DT), math.radians(TURN_DEG) / (SUBSTEPS * DT)
    twist = {FORWARD: (speed, 0.0), STAND: (0.0, 0.0), TURN_CW: (0.0, -omega),
             TURN_CCW: (0.0, omega)}  # fmt: skip
    rng = random.Random(7)
    ends = set()
    for episode in range(6):
        stepped, driven = arena(starts="random", seed=3), arena(starts="random", seed=3)
        assert stepped.reset(episode=episode) == driven.reset(episode=episode)
        while not stepped.done:
            acts = [rng.choice((FORWARD, FORWARD, TURN_CW, TURN_CCW, STAND)) for _ in range(2)]
            assert driven.drive([twist[a] for a in acts]) == stepped.step(acts)
            assert driven.poses() == stepped.poses()
        assert driven.outcome == stepped.outcome
        ends.add(stepped.outcome)
    assert COLLISION in ends  # the walk meets the rules' end, not only the step limit
    with pytest.raises(ValueError, match="2 twists"):
        driven.drive([(speed, 0.0)])


def test_actions_are_validated():
    env = arena()
    env.reset(((300.0, 300.0, 90.0), FAR_AWAY))
    for bad in ([0], [0, 4], [0, -1], [0, 1.0], [0, True]):
        with pytest.raises(ValueError):
            env.step(bad)
    with pytest.raises(ValueError, match="overlaps"):
        env.reset(((300.0, 300.0, 90.0), (350.0, 300.0, 90.0)))


# -- grasp, carry, deliver ------------------------------------------------------------------------
BELOW_BOX = ((800.0, 1000.0 - R - 10.0, 90.0), (1000.0, 1000.0 - R - 10.0, 90.0))


def test_touching_the_box_grasps_it_and_the_holder_waits_for_its_teammate():
    env = arena()
    env.reset(BELOW_BOX)
    res = env.step([FORWARD, STAND])
    assert res.rewards == (GRASP_REWARD, 0.0) and not res.terminated
    assert robot_values(res.observation, 0)[7] == 1 and robot_values(res.observation, 1)[7] == 0
    held = env.poses()[0]
    for a in (FORWARD, TURN_CW, TURN_CCW):  # a holding robot's actions do nothing yet
        res = env.step([a, STAND])
        assert res.rewards == (0.0, 0.0)
        assert env.poses()[0] == pytest.approx(held, abs=0.1)  # the weld settles, no more
    assert env.frame()["grasps"] == [1, 0] and not env.frame()["carrying"]
    # once grasped: d measures the box's centre to the goal region, p points at the goal
    box_y = env.frame()["box"][1]
    assert robot_values(res.observation, 0)[5] == distance_bin(1400.0 - box_y)
    assert robot_values(res.observation, 0)[6] == 4
    res = env.step([STAND, FORWARD])
    assert res.rewards == (0.0, GRASP_REWARD)
    assert env.frame()["carrying"]


def test_both_holding_carry_the_box_into_the_goal():
    env = arena()
    env.reset(BELOW_BOX)
    env.step([FORWARD, FORWARD])  # both grasp in one step
    box0 = env.frame()["box"]
    res = env.step([FORWARD, FORWARD])
    box1 = env.frame()["box"]
    assert box1[1] - box0[1] > 30.0 and abs(box1[0] - box0[0]) < 5.0  # the box moved up
    steps = 0
    while not res.terminated:
        res = env.step([FORWARD, FORWARD])
        steps += 1
        assert steps < 20
    assert env.outcome == DELIVERED and res.rewards == (DELIVERY_REWARD, DELIVERY_REWARD)
    assert not res.truncated
    x, y, _ = env.frame()["box"]
    assert 600.0 <= x <= 1200.0 and 1400.0 <= y <= 1800.0
    with pytest.raises(RuntimeError, match="reset"):
        env.step([STAND, STAND])


def test_turning_together_turns_the_carried_box_slowly():
    """Each holder turning on the spot also holds its own centre still, which a rigid group
    cannot do while it turns: the group turns, by much less than 25 degrees a step."""
    env = arena()
    env.reset(BELOW_BOX)
    env.step([FORWARD, FORWARD])
    a0 = env.frame()["box"][2]
    for _ in range(3):
        env.step([TURN_CCW, TURN_CCW])
    turned = (env.frame()["box"][2] - a0) % 360.0
    assert 5.0 < turned < 25.0
    for _ in range(3):
        env.step([TURN_CW, TURN_CW])
    assert abs((env.frame()["box"][2] - a0 + 180.0) % 360.0 - 180.0) < 2.0


# -- collisions and truncation ------------------------------------------------------------------
@pytest.mark.parametrize(
    ("start", "actions", "what"),
    [
        (((R + 20.0, 900.0, 180.0), FAR_AWAY), [FORWARD, STAND], "wall"),
        (((1300.0 - R - 20.0, 400.0, 0.0), FAR_AWAY), [FORWARD, STAND], "obstacle"),
        (((300.0, 500.0, 0.0), (300.0 + 2 * R + 20.0, 500.0, 180.0)), [FORWARD, STAND], "robot"),
        (((300.0, 500.0, 0.0), (300.0 + 2 * R + 20.0, 500.0, 180.0)), [STAND, FORWARD], "robot"),
    ],
)
def test_every_collision_ends_the_episode(start, actions, what):
    env = arena(WALLED, collision_reward=-2.0)
    env.reset(start)
    res = env.step(actions)
    assert res.terminated and not res.truncated, what
    assert env.outcome == COLLISION and res.rewards == (-2.0, -2.0)


def test_a_carried_box_hitting_a_wall_ends_the_episode():
    # the box 40 mm below the top wall, its holders below it
    near_top = ArenaLayout(
        name="top", target=(700.0, 1100.0, 1560.0, 1760.0), goal=(0.0, 300.0, 0.0, 300.0),
        width=1800.0, height=1800.0,
    )  # fmt: skip
    env = arena(near_top)
    env.reset(((800.0, 1560.0 - R - 10.0, 90.0), (1000.0, 1560.0 - R - 10.0, 90.0)))
    res = env.step([FORWARD, FORWARD])
    assert env.frame()["carrying"] and not res.terminated
    for _ in range(3):
        res = env.step([FORWARD, FORWARD])
        if res.terminated:
            break
    assert env.outcome == COLLISION


def test_a_carried_box_hitting_an_obstacle_ends_the_episode():
    blocked = ArenaLayout(
        name="blocked", target=OPEN.target, goal=OPEN.goal, width=1800.0, height=1800.0,
        obstacles=(((700.0, 1240.0), (1100.0, 1240.0), (1100.0, 1300.0), (700.0, 1300.0)),),
    )  # fmt: skip
    env = arena(blocked)
    env.reset(BELOW_BOX)
    env.step([FORWARD, FORWARD])
    res = env.step([FORWARD, FORWARD])
    assert res.terminated and env.outcome == COLLISION


def test_episodes_are_truncated_at_max_steps():
    env = arena(max_steps=7)
    env.reset(((300.0, 300.0, 90.0), FAR_AWAY))
    for t in range(1, 8):
        res = env.step([TURN_CW, STAND])
        assert res.truncated == (t == 7) and not res.terminated
    assert env.outcome == STEP_LIMIT and env.steps == 7


# -- starts, layouts, specs ----------------------------------------------------------------------
def test_paper_room_keeps_every_coordinate_of_table_2():
    lay = load_arena("paper")
    assert (lay.width, lay.height) == (1800.0, 3000.0)
    assert lay.target == (675.0, 900.0, 2307.0, 2538.0)
    assert lay.goal == (450.0, 1350.0, 2760.0, 3000.0)
    assert [[p[:2] for p in lay.starts[t]] for t in ("test1", "test2", "test3")] == [
        [(337.0, 115.0), (1462.0, 115.0)],
        [(112.0, 1500.0), (514.0, 115.0)],
        [(337.0, 115.0), (562.0, 1500.0)],
    ]
    env = Arena(lay, 2)
    sets = env.evaluation_starts()
    held = ["tests", "perturbed", "random"]
    assert list(sets) == [*held, *(f"{k}-noisy" for k in held)]
    assert [len(sets[k]) for k in held] == [3, 30, 100]
    assert env.reference_start() == lay.starts["test1"]
    for start in sets["tests"] + sets["perturbed"] + sets["random"]:
        env.reset(start)  # every start is free


def test_the_held_out_evaluation_sets_are_the_committed_file_and_keep_their_rules():
    from world import arena_sets

    env = Arena(load_arena("paper"), 2)
    committed = arena_sets.builtin_file("paper").read_text()
    assert arena_sets.dumps(arena_sets.make_sets(env)) == committed  # regenerated: the same
    sets = env.evaluation_starts()
    tests = sets["tests"]
    assert tests == tuple(load_arena("paper").starts[t] for t in ("test1", "test2", "test3"))
    for k, start in enumerate(sets["perturbed"]):
        test = tests[k // arena_sets.PERTURBED_PER_TEST]
        assert start != test
        for (x, y, h), (tx, ty, th) in zip(start, test, strict=True):
            moved, turned = math.hypot(x - tx, y - ty), abs((h - th + 180.0) % 360.0 - 180.0)
            assert moved <= arena_sets.PERTURB_MM + 1e-3 and turned <= arena_sets.PERTURB_DEG + 1e-3
            assert moved > 0.0 and turned > 0.0  # every robot of a perturbed test is moved
        assert env.is_free(start, arena_sets.MIN_GAP_MM - 1e-3)
    assert len(set(sets["perturbed"])) == 30 and len(set(sets["random"])) == 100
    for start in sets["random"]:  # the 210 mm rule (rims from everything, 410 mm apart)
        assert min(solid_gap(p, env.layout) for p in start) >= 210.0 - 1e-3
        (x1, y1, _), (x2, y2, _) = start
        assert math.hypot(x1 - x2, y1 - y2) >= 2 * R + 410.0 - 1e-3
    # the noisy variants: the same starts, played with sensor noise (evaluation only)
    for name in arena_sets.HELD_OUT:
        assert sets[f"{name}-noisy"] == sets[name]
        assert env.evaluation_overrides(f"{name}-noisy") == {"sensor_noise": 10.0,
                                                             "bearing_noise": 5.0}  # fmt: skip
        assert env.evaluation_overrides(name) == {}


def _xy(start) -> tuple:
    """A start's robot positions, to the 0.001 mm the committed sets keep."""
    return tuple((round(p[0], 3), round(p[1], 3)) for p in start)


def test_training_never_draws_a_held_out_start():
    """30,000 training episodes of the held-out sets' own seeds (numpy reads
    default_rng([140002, 0]) as default_rng(140002)) and 10,000 of seed 0, drawn as a reset
    draws them (Arena.training_start, no physics), and a PettingZoo env's resets seeded
    alike: not one perturbed or random held-out start among them."""
    from world import arena_sets
    from world.pettingzoo import khepera_arena

    lay = load_arena("paper")
    sets = arena_sets.load_sets("paper", 2)
    held = {_xy(s) for name in ("perturbed", "random") for s in sets[name]}
    assert len(held) == 130
    for seed, episodes in ((arena_sets.PERTURB_SEED, 30_000), (arena_sets.RANDOM_SEED, 30_000),
                           (0, 10_000)):  # fmt: skip
        env = Arena(lay, 2, seed=seed)  # arena-paper's starts: the random set's own rule
        drawn = {_xy(env.training_start(e)) for e in range(episodes)}
        assert len(drawn) == episodes and not drawn & held, seed
    mix = Arena(lay, 2, seed=arena_sets.RANDOM_SEED, starts="mix", start_clearance=40.0)
    assert not {_xy(mix.training_start(e)) for e in range(2_000)} & held
    for seed in (arena_sets.PERTURB_SEED, arena_sets.RANDOM_SEED):
        penv = khepera_arena.parallel_env()  # resets continue one generator, seeded once
        penv.reset(seed=seed)
        drawn = {_xy(penv.world.poses())}
        for _ in range(150):
            penv.reset()
            drawn.add(_xy(penv.world.poses()))
        assert len(drawn) == 151 and not drawn & held, seed
    with pytest.raises(ValueError, match="2\\*\\*64"):
        Arena(lay, 2, seed=1 << 64)
    with pytest.raises(ValueError, match="episode number"):
        Arena(lay, 2).reset(episode=1 << 64)


def test_a_noisy_evaluation_set_plays_in_noisy_worlds_the_training_world_stays_clean():
    from deploy.evaluation import evaluation_plan, evaluation_worlds

    spec = load_spec(ROOT / "deploy" / "specs" / "arena-learn.toml")
    env = spec.world.build(spec.world_seed())
    plan = evaluation_plan(spec, env, "tests-noisy", ("qtable",))
    assert dict(plan.world) == {"sensor_noise": 10.0, "bearing_noise": 5.0}
    worlds = evaluation_worlds(spec, plan)
    assert len(worlds) == 3 and all(w.sensor_noise == 10.0 for w in worlds)
    assert all(w.bearing_noise == 5.0 for w in worlds) and env.sensor_noise == 0.0
    clean = evaluation_worlds(spec, evaluation_plan(spec, env, "tests", ("qtable",)))
    assert all(w.sensor_noise == 0.0 for w in clean)
    with pytest.raises(ValueError, match="has no start set 'bottom-row'"):
        evaluation_plan(spec, env, "bottom-row", ("qtable",))


def test_random_starts_are_seeded_by_episode_and_keep_clear():
    a, b = Arena(load_arena("paper"), 2, seed=5), Arena(load_arena("paper"), 2, seed=5)
    firsts = [a.reset(episode=e) for e in range(30)]
    assert [b.reset(episode=e) for e in reversed(range(30))][::-1] == firsts  # any order
    assert len(set(firsts)) > 20
    for e in range(30):
        a.reset(episode=e)
        for i in range(2):
            assert 0 not in robot_values(a.observations()[0], i)[:5]  # 210 mm clear: none near


def _segment_distance(px, py, a, b) -> float:
    (ax, ay), (bx, by) = a, b
    dx, dy = bx - ax, by - ay
    t = max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy)))
    return math.hypot(px - ax - t * dx, py - ay - t * dy)


def solid_gap(pose, lay) -> float:
    """The gap from a robot's rim at ``pose`` to the nearest wall, obstacle or the box, by
    plane geometry (the robot's centre is outside every obstacle and the box here)."""
    x, y = pose[0], pose[1]
    x0, x1, y0, y1 = lay.target
    polys = [*lay.obstacles, ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
    edges = [(p[k], p[(k + 1) % len(p)]) for p in polys for k in range(len(p))]
    nearest = min(_segment_distance(x, y, a, b) for a, b in edges)
    return min(x, lay.width - x, y, lay.height - y, nearest) - R


def _key(start) -> tuple:
    """A start's poses to 1e-6 (mm, degrees in 0..360): what reset drew, read back."""
    return tuple((round(x, 6), round(y, 6), round(h % 360.0, 6)) for x, y, h in start)


def test_training_start_sets_random_with_clearance_tests_and_mix():
    lay = load_arena("paper")
    tests = [lay.starts[t] for t in ("test1", "test2", "test3")]
    for clearance in (40.0, 210.0):  # rims that far from walls, obstacles and the box
        near = Arena(lay, 2, seed=9, start_clearance=clearance)
        gaps, apart = [], []
        for e in range(300):
            (xa, ya, _), (xb, yb, _) = poses = near.training_start(e)
            gaps += [solid_gap(p, lay) for p in poses]
            apart.append(math.hypot(xa - xb, ya - yb) - 2 * R)
        assert min(gaps) >= clearance - 1e-9 and min(gaps) < clearance + 30.0
        assert min(apart) >= 410.0 - 1e-9  # and 410 mm from each other
    mix = Arena(lay, 2, seed=9, starts="mix", tests_share=0.25, start_clearance=40.0)
    twin = Arena(lay, 2, seed=9, starts="mix", tests_share=0.25, start_clearance=40.0)
    drawn = []
    for e in range(400):
        mix.reset(episode=e)
        drawn.append(_key(mix.poses()))
    again = []
    for e in reversed(range(400)):  # seeded by (seed, episode) alone: any order; the same
        start = twin.training_start(e)  # start as reset places, without the physics
        again.append(_key(start))
    assert again[::-1] == drawn
    as_tests = {_key(t) for t in tests}
    from_tests = [d in as_tests for d in drawn]
    assert 0.18 < sum(from_tests) / 400 < 0.32  # 25 % expected: 100 +- 3.5 sd
    assert {d for d in drawn if d in as_tests} == as_tests  # every test comes up
    none = Arena(lay, 2, seed=9, starts="mix", tests_share=0.0)
    for e in range(20):
        none.reset(episode=e)
        assert _key(none.poses()) not in as_tests
    only = Arena(lay, 2, seed=9, starts="mix", tests_share=1.0)
    for e in range(20):
        only.reset(episode=e)
        assert _key(only.poses()) in as_tests
    with pytest.raises(SpecError, match="tests_share applies to starts = 'mix' only"):
        spec_from_dict({"world": {"kind": "arena", "tests_share": 0.5}})
    with pytest.raises(SpecError, match="start_clearance applies"):
        spec_from_dict({"world": {"kind": "arena", "starts": "tests", "start_clearance": 40}})
    with pytest.raises(SpecError, match="applies to kind 'arena' only"):
        spec_from_dict({"world": {"kind": "grid", "start_clearance": 40}})


def test_arena_spec_is_table_4_and_keys_are_checked_per_kind(tmp_path):
    spec = load_spec(ROOT / "deploy" / "specs" / "arena-paper.toml")
    ln = spec.learner
    assert (ln.epsilon, ln.epsilon_decay, ln.delta_win, ln.delta_lose, ln.alpha, ln.gamma) == (
        0.8, 0.7, 0.25, 0.45, 0.15, 0.96,
    )  # fmt: skip
    assert (spec.world.kind, spec.world.max_steps, spec.world.agents) == ("arena", 2000, 2)
    env = spec.world.build(spec.world_seed())
    assert env.n_actions == 4 and env.action_names == ("forward", "turn-cw", "turn-ccw", "stand")
    assert env.state_space.size == (3**5 * 9 * 9 * 2) ** 2  # about 1.5e9
    with pytest.raises(SpecError, match="applies to kind 'arena' only"):
        spec_from_dict({"world": {"kind": "grid", "sensor_noise": 1.0}})
    with pytest.raises(SpecError, match="applies to kind 'grid' only"):
        spec_from_dict({"world": {"kind": "arena", "obstacles": 3}})
    with pytest.raises(SpecError, match="observation"):
        spec_from_dict({"world": {"kind": "arena", "observation": "global"}})
    bad = tmp_path / "bad.toml"
    bad.write_text('[world]\nkind = "arena"\nlayout = "nowhere.toml"\n')
    with pytest.raises(SpecError, match=r"nowhere\.toml"):
        load_spec(bad)


# -- determinism -----------------------------------------------------------------------------
DIGEST = """
import hashlib, json, random, sys
from world.arena import Arena, load_arena
env = Arena(load_arena("paper"), 2, 300, sensor_noise=20.0, bearing_noise=5.0, seed=11)
rng = random.Random(4)
h = hashlib.sha256()
for e in range(6):
    env.reset(episode=e)
    while True:
        res = env.step([rng.randrange(4), rng.randrange(4)])
        h.update(json.dumps([res, env.frame()]).encode())
        if res.terminated or res.truncated:
            break
print(h.hexdigest())
"""


def test_same_seed_and_actions_give_bit_identical_states_in_any_process():
    def child() -> str:
        return subprocess.run(
            [sys.executable, "-c", DIGEST], capture_output=True, text=True, cwd=ROOT,
            timeout=120, check=True,
        ).stdout.strip()  # fmt: skip

    here = io.StringIO()
    with contextlib.redirect_stdout(here):
        exec(DIGEST, {})
    assert child() == child() == here.getvalue().strip()


def test_a_reset_does_not_depend_on_earlier_episodes():
    """The space is rebuilt at every reset: episode 3 after episodes 0-2 is episode 3 alone."""

    def play(env, e):
        env.reset(episode=e)
        trace = []
        r = random.Random(e)
        while True:
            res = env.step([r.randrange(4), r.randrange(4)])
            trace.append((res, env.frame()))
            if res.terminated or res.truncated:
                return hashlib.sha256(json.dumps(trace).encode()).hexdigest()

    a = Arena(load_arena("paper"), 2, 200, seed=2)
    b = Arena(load_arena("paper"), 2, 200, seed=2)
    for e in range(3):
        play(a, e)
    assert play(a, 3) == play(b, 3)


# -- the arena over the bus ----------------------------------------------------------------------
@pytest.mark.multiprocess
@pytest.mark.parametrize("name", ["arena-paper", "arena-learn"])
def test_up_with_the_arena_gives_the_same_snapshots_as_local_training(tmp_path, name):
    """arena-learn: mixed starts and shaped rewards are the same over the bus."""
    spec = str(ROOT / "deploy" / "specs" / f"{name}.toml")
    common = ["--spec", spec, "--episodes", "20", "--seed", "3", "--runs-dir", str(tmp_path),
              "--no-progress"]  # fmt: skip
    r = run_wolfpack("up", *common, "--run", "dist", "--no-approximator",
                     "--listen", f"tcp/127.0.0.1:{free_port()}", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "distributed" in r.stdout
    r = run_wolfpack("train", "--local", *common, "--run", "local", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    dist, local = RunDir(tmp_path / "dist"), RunDir(tmp_path / "local")
    assert_same_snapshots(dist, local)
    records = dist.read_episodes()
    assert [rec["episode"] for rec in records] == list(range(20))
    # every field of every record (steps, returns, delivered, outcome, shaped returns), but
    # the in-process run's greedy checks
    assert records == [{k: v for k, v in rec.items() if not k.startswith("greedy")}
                       for rec in local.read_episodes()]  # fmt: skip
    assert all(("shaped_returns" in rec) == (name == "arena-learn") for rec in records)
    if name == "arena-learn":  # the bus run's returns, shaped and not, against the world's
        replay_run(load_spec(dist.path / "spec.toml"), records)
    info = json.loads((dist.path / "report.json").read_text())
    assert info["bus"]["drops"] == {} and info["agents"] == 2


def replay_run(spec, records) -> None:
    """The run of ``spec`` again in this process (its robots, its world noting every
    episode's actions), then each of ``records`` (a bus run's episodes.jsonl) against a
    replay of its episode's actions in a fresh world, the returns summed from the world's
    own rewards (tests/test_shaping.py's assert_records_replay)."""
    world = Recorder(spec.world.build(spec.world_seed()))
    robots = make_robots(spec, world.n_actions, world.observation_space)
    run_episodes([world], robots, len(records), drain_every=spec.checkpoint_every,
                 shaping=spec.shaping())  # fmt: skip
    fresh = spec.world.build(spec.world_seed())
    assert_records_replay(records, dict.fromkeys(world.actions, fresh), world.actions,
                          spec.shaping())  # fmt: skip


def test_the_fast_queries_agree_with_pymunks_public_api():
    env = Arena(load_arena("paper"), 2, seed=1)
    rng = random.Random(3)
    for e in range(5):
        env.reset(episode=e)
        space, fast = env._space, env._fast
        for _ in range(200):
            a = (rng.uniform(-50, 1850), rng.uniform(-50, 3050))
            b = (a[0] + rng.uniform(-900, 900), a[1] + rng.uniform(-900, 900))
            flt = env._filters[rng.randrange(2)]
            hit = space.segment_query_first(a, b, 0.0, flt)
            assert fast.ray(a, b, flt) == (None if hit is None else hit.alpha)
            assert fast.gap(env._box_shape, *a) == env._box_shape.point_query(a).distance
        for body in (*env._robots, env._box):
            assert fast.position(body) == tuple(body.position)
            assert fast.angle(body) == body.angle


class _Counted(Arena):
    """The arena, counting the physics steps pymunk's own ``Space.step`` takes (the real
    method runs: each space is given a counting wrapper of its bound ``step``)."""

    pymunk_steps = 0

    def _build(self) -> None:
        super()._build()
        step = self._space.step

        def counted(dt: float) -> None:
            self.pymunk_steps += 1
            step(dt)

        self._space.step = counted


class _PymunkStepped(_Counted):
    """Every physics step through pymunk's ``Space.step`` (the arena calls chipmunk's
    ``cpSpaceStep`` itself once pymunk has nothing to check or schedule)."""

    _added = property(lambda self: True, lambda self, value: None)


def test_stepping_chipmunk_directly_changes_no_bit():
    rng = random.Random(5)
    fast, slow = (cls(load_arena("paper"), 2, seed=4, observation="local", starts="mix",
                      start_clearance=40.0) for cls in (_Counted, _PymunkStepped))  # fmt: skip
    grasps = steps = crashes = 0
    for e in range(40):
        assert fast.reset(episode=e) == slow.reset(episode=e)
        while not fast.done:
            acts = [rng.choice((0, 0, 0, 1, 2, 3)) for _ in range(2)]
            a, b = fast.step(acts), slow.step(acts)
            assert a == b and fast.frame() == slow.frame()
            assert fast.potentials() == slow.potentials()
            grasps += sum(1 for r in a.rewards if r >= 1.0)
            steps += 1
        assert slow.done and fast.outcome == slow.outcome
        crashes += fast.outcome == COLLISION
    assert grasps  # the episodes include grasps (joints added during an episode)
    # pymunk stepped every physics step of one (a crash ends its step early) and, of the
    # other, only the first after a build (a reset) or a grasp
    n = fast.substeps
    assert n * (steps - crashes) + crashes <= slow.pymunk_steps <= n * steps
    assert 40 <= fast.pymunk_steps <= 40 + grasps < slow.pymunk_steps / 10


def test_wolfpack_eval_runs_table_2s_tests_with_every_method(tmp_path):
    common = ["--runs-dir", str(tmp_path), "--run", "ev"]
    r = run_wolfpack("train", "--local", "--spec", "arena-paper", "--episodes", "6",
                     "--no-progress", *common, cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    r = run_wolfpack("eval", "--method", "all", *common, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads((tmp_path / "ev" / "eval-tests.json").read_text())
    assert report["starts"] == "tests" and report["n_starts"] == 3
    assert [m["method"] for m in report["methods"]] == ["qtable", "kernel", "mlp"]
    assert all(m["starts"] == 3 for m in report["methods"])
    # the table's own row is the learners' greedy rollout (eq. 26), test by test
    spec = load_spec(tmp_path / "ev" / "spec.toml")
    env = spec.world.build(spec.world_seed())
    rd = RunDir(tmp_path / "ev")
    robots = [Robot(i, WoLFPHC.from_snapshot(rd.read_snapshot(i)), env.observation_space)
              for i in (0, 1)]  # fmt: skip
    rolls = [greedy_rollout(env, robots, s) for s in env.evaluation_starts()["tests"]]
    table = report["methods"][0]
    assert table["delivered_by_start"] == [r.delivered for r in rolls]
    assert table["steps_by_start"] == [r.steps for r in rolls]
    assert table["delivered"] == sum(r.delivered for r in rolls)
    assert report["methods"][0]["approximator_share"] == 0.0
    assert report["methods"][1]["approximator_share"] > 0.0  # six episodes leave much unseen
    assert (tmp_path / "ev" / "eval-tests.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "kernel" in r.stdout and "/3" in r.stdout
    r = run_wolfpack("eval", "--starts", "bottom-row", *common, cwd=tmp_path)
    assert r.returncode == 2 and "has no start set" in r.stderr


# Digests of a short arena-paper run (seed 3, 30 episodes, in-process), computed on main before
# reward shaping, start sets and the held-out evaluation sets were added: none of them may
# change what arena-paper learns.
ARENA_PAPER_SPEC_DIGEST = "a461b22e6abc115b"
ARENA_PAPER_SNAPSHOTS_SHA256 = "7e1f1f9b8fd1a97049b90ca4a7ad2e39aa0483ab80979e1daffcf674aafda4c9"
ARENA_PAPER_EPISODES_SHA256 = "c3a94a7c7799a950e03fc0ddbe0a166556c157c033a588e43ca382654332a8b9"


def test_arena_paper_learns_exactly_what_it_learned_before_shaping_existed():
    from deploy.local import train_local

    spec = load_spec(ROOT / "deploy" / "specs" / "arena-paper.toml")
    assert spec.digest() == ARENA_PAPER_SPEC_DIGEST
    run = train_local(spec.with_overrides(seed=3, episodes=30))
    h = hashlib.sha256()
    for r in run.robots:
        h.update(r.snapshot())
    assert h.hexdigest() == ARENA_PAPER_SNAPSHOTS_SHA256
    records = [{k: v for k, v in r.items() if not k.startswith("greedy")} for r in run.records]
    assert "shaped_returns" not in records[0]
    digest = hashlib.sha256(json.dumps(records, sort_keys=True).encode()).hexdigest()
    assert digest == ARENA_PAPER_EPISODES_SHA256


@pytest.mark.multiprocess
def test_up_evaluates_arena_learn_on_a_held_out_noisy_set_as_in_process(tmp_path):
    """``wolfpack up --spec arena-learn --evaluate perturbed-noisy``: the world drives the agent
    processes over the 30 perturbed tests in noisy worlds; every method's figures equal the
    in-process evaluation of the same run (the service's saved models)."""
    from deploy.evaluation import run_evaluation

    text = (ROOT / "deploy" / "specs" / "arena-learn.toml").read_text()
    assert "timeout = 0.1\n" in text
    spec = tmp_path / "arena-learn.toml"  # a loaded machine must not turn answers into fallbacks
    spec.write_text(text.replace("timeout = 0.1\n", "timeout = 5.0\n", 1))
    r = run_wolfpack("up", "--spec", str(spec), "--episodes", "20", "--seed", "3",
                     "--runs-dir", str(tmp_path), "--run", "heldout", "--no-progress",
                     "--evaluate", "perturbed-noisy",
                     "--listen", f"tcp/127.0.0.1:{free_port()}", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    rd = RunDir(tmp_path / "heldout")
    dist = json.loads((rd.path / "eval-perturbed-noisy.json").read_text())
    assert dist["robots"] == "agent processes" and dist["n_starts"] == 30
    assert dist["world"] == {"bearing_noise": 5.0, "sensor_noise": 10.0}
    local = run_evaluation(load_spec(rd.path / "spec.toml"), rd,
                           methods=["qtable", "kernel", "mlp"], starts="perturbed-noisy",
                           png=False, log=lambda *_: None)  # fmt: skip
    assert [m["method"] for m in dist["methods"]] == ["qtable", "kernel", "mlp"]
    for got, want in zip(dist["methods"], local["methods"], strict=True):
        assert got == want, got["method"]
    assert all(len(m["steps_by_start"]) == 30 for m in dist["methods"])
    # Apart from evaluation_plan and evaluation_worlds (which both sides share): the table's
    # team played here from the committed file's perturbed starts, start k in an arena given
    # the noise by hand and reset as episode EPISODE_BASE + k, gives the table's row; the
    # same starts in a clean arena read otherwise
    from world.arena_sets import load_sets
    from world.evaluation import EPISODE_BASE

    spec = load_spec(rd.path / "spec.toml")
    kw = {"observation": "local", "seed": spec.world_seed()}
    noisy = Arena(load_arena("paper"), 2, spec.world.max_steps, sensor_noise=10.0,
                  bearing_noise=5.0, **kw)  # fmt: skip
    clean = Arena(load_arena("paper"), 2, spec.world.max_steps, **kw)
    robots = [Robot(i, WoLFPHC.from_snapshot(rd.read_snapshot(i)), noisy.observation_space)
              for i in (0, 1)]  # fmt: skip
    steps, delivered, differ = [], [], 0
    for k, start in enumerate(load_sets("paper", 2)["perturbed"]):
        differ += clean.reset(start, episode=EPISODE_BASE + k) != noisy.reset(
            start, episode=EPISODE_BASE + k
        )
        obs = noisy.observations()
        while not noisy.done:
            obs = noisy.step([r.greedy_action(o) for r, o in zip(robots, obs, strict=True)])[4]
        steps.append(noisy.steps)
        delivered.append(noisy.outcome == DELIVERED)
    table = dist["methods"][0]
    assert (table["steps_by_start"], table["delivered_by_start"]) == (steps, delivered)
    # noise 10 mm, 5 degrees: the first readings of 9 of the 30 starts move a bin (measured);
    # none would if the evaluation world were given no noise
    assert differ >= 1
