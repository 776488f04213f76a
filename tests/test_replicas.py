"""Lanes: every tick carries L copies of the task (L = 1 plain, R for [world] replicas = R,
or an evaluation's lanes), one obs per agent and tick; the same run in one process and over
the bus, byte for byte, through a crash and a rollback too."""

from __future__ import annotations

import random
import re
import signal
import time

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_faults import Up

from agents.robot import Robot
from bus.codec import Message, MessageError
from bus.net import free_port
from bus.ticks import Act, Obs
from deploy.local import make_robots, run_episodes
from deploy.spec import load_spec
from storage.rundir import RunDir
from world.config import WorldConfig
from world.episodes import Lockstep

from conftest import PAPER, ROOT, run_wolfpack
from test_distributed import assert_same_snapshots


def grid(replicas: int, max_steps: int = 60) -> list:
    return WorldConfig(max_steps=max_steps, replicas=replicas).build_replicas(0)


def without_greedy(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if not k.startswith("greedy")} for r in records]


def test_replicas_play_every_episode_once_and_drain_before_each_checkpoint():
    rng = random.Random(0)
    loop = Lockstep(grid(3), 20, drain_every=6)
    started: dict[int, int] = {}
    finished: list[int] = []
    while not loop.finished:
        views = loop.views()
        episodes = views[0].episode
        for r, e in enumerate(episodes):
            if e is not None:
                assert started.setdefault(e, r) == r  # an episode stays in its replica
        if len(finished) % 6 == 0:  # just after a checkpoint: no episode of an older block
            assert all(e is None or e >= len(finished) for e in episodes)
        nil = loop.expected_nil()
        actions = [[None if n else rng.randrange(5) for n in nil] for _ in views]
        for summary in loop.advance(actions):
            finished.append(summary.episode)
            assert summary.replica == started[summary.episode]
            block = len(finished) // 6
            if len(finished) % 6 == 0:  # the block is done: all of it, nothing of the next
                assert sorted(finished[-6:]) == list(range(6 * (block - 1), 6 * block))
    assert sorted(finished) == list(range(20)) and sorted(started) == list(range(20))
    assert [started[e] for e in range(3)] == [0, 1, 2]  # replica r's first episode is r


def test_one_lane_is_the_textbook_loop_of_one_world():
    """run_episodes (the lockstep of lanes, the policies) with one world equals the plain
    loop of one world: reset, each robot observes and acts (Robot.observe), step."""
    spec = load_spec(ROOT / "deploy" / "specs" / "grid-paper-trace.toml")
    env = spec.world.build(0)
    lanes = make_robots(spec, env.n_actions, env.observation_space)
    run_episodes(env, lanes, 15)
    plain = make_robots(spec, env.n_actions, env.observation_space)
    for episode in range(15):
        env.reset(episode=episode)
        obs, rewards, term, trunc = env.observations(), (0.0, 0.0), False, False
        while True:
            acts = [r.observe(o, rw, term, trunc) for r, o, rw in zip(plain, obs, rewards,
                                                                      strict=True)]  # fmt: skip
            if term or trunc:
                break
            res = env.step(acts)
            obs, rewards, term, trunc = res.observations, res.rewards, res.terminated, res.truncated
    assert [r.snapshot() for r in lanes] == [r.snapshot() for r in plain]


def test_a_learner_keeps_one_trace_per_replica():
    spec = load_spec(ROOT / "deploy" / "specs" / "grid-paper-trace.toml")
    env = spec.world.build(0)
    (robot,) = make_robots(spec, env.n_actions, env.observation_space)[:1]
    assert isinstance(robot, Robot)
    robot.decide([3, 7], [0.0, 0.0], [False, False], [False, False])
    robot.decide([4, 8], [0.0, 0.0], [False, False], [False, False])
    robot.learn()
    learner = robot.learner
    assert learner._trace and learner._slot_traces[1]  # replica 0's and replica 1's
    with pytest.raises(ValueError, match="in progress"):
        learner.to_snapshot()
    robot.decide([5, 9], [0.0, 1.0], [False, True], [False, False])
    assert 1 not in learner._slot_traces or not learner._slot_traces[1]
    assert learner.episodes == 1 and learner._trace  # replica 0 plays on


def replica_lists(n: int, inner):
    return st.lists(inner, min_size=n, max_size=n)


json_like = (
    st.none() | st.booleans() | st.integers(-3, 2**64 - 1) | st.floats() | st.text(max_size=3)
)


@settings(max_examples=400, deadline=None)
@given(st.integers(1, 3).flatmap(lambda n: st.fixed_dictionaries(
    {"v": st.just(3)},
    optional={
        "tick": json_like,
        "episode": replica_lists(n, st.none() | st.integers(-1, 5)) | json_like,
        "step": replica_lists(n, json_like | st.integers(0, 5)),
        "observation": replica_lists(n, st.lists(st.integers(-1, 9) | json_like, max_size=3)),
        "reward": replica_lists(n, json_like) | replica_lists(n + 1, st.floats(0, 1)),
        "terminated": replica_lists(n, st.booleans() | json_like),
        "truncated": replica_lists(n, st.booleans()),
        "method": st.none() | st.sampled_from(["qtable", "mlp", "svm"]) | json_like,
        "action": replica_lists(n, st.none() | st.integers(-1, 70000) | json_like),
        "saved": json_like,
        "answered": json_like,
        "fallbacks": st.none() | st.dictionaries(st.text(max_size=3), json_like, max_size=2),
    },
)), st.sampled_from([Obs, Act]))  # fmt: skip
def test_the_tick_messages_fast_paths_accept_exactly_what_the_validators_accept(d, cls):
    d["kind"] = cls.kind
    payload = msgpack.packb(d)
    try:
        expected = Message.decode.__func__(cls, payload)
    except MessageError as exc:
        with pytest.raises(MessageError) as got:
            cls.decode(payload)
        assert got.value.reason == exc.reason
    else:
        assert cls.decode(payload) == expected


def test_tick_messages_round_trip_and_retired_ones_are_refused_saying_what_changed():
    obs = Obs(9, (4, None), (3, 0), ((2, 1, 0, 7, 1, 0), ()), (1.0, 0.0), (False, False),
              (True, False))  # fmt: skip
    assert Obs.decode(obs.encode()) == obs and obs.lanes == 2 and obs.method is None
    assert obs.encode() == Obs.pack(
        *(
            getattr(obs, f)
            for f in ("tick", "episode", "step", "observation", "reward", "terminated", "truncated")
        )
    )
    evaluating = Obs(9, (4,), (3,), ((2, 1, 0, 7, 1, 0),), (0.0,), (False,), (False,), "mlp")
    assert Obs.decode(evaluating.encode()).method == "mlp"
    act = Act(9, (None, None), 20)
    assert Act.decode_for(act.encode(), 5, 2) == act
    assert act.encode() == Act.pack(9, (None, None), 20)
    with pytest.raises(MessageError, match="2 actions for 3 lanes"):
        Act.decode_for(act.encode(), 5, 3)
    with pytest.raises(MessageError, match="idle lane"):  # an idle lane with an observation
        Obs.decode(msgpack.packb({**msgpack.unpackb(obs.encode()), "episode": [None, None]}))
    old = {
        (1, "obs"): "carried one world; since obs version 3",
        (2, "obs"): "carried the replicas of a replicated run",
        (1, "act"): "answered one world; since act version 3",
        (2, "act"): "answered the replicas",
    }
    for (v, kind), why in old.items():
        cls = Obs if kind == "obs" else Act
        with pytest.raises(MessageError, match=why) as exc:
            cls.decode(msgpack.packb({"v": v, "kind": kind, "tick": 0}))
        assert exc.value.reason == "version"
    for kind, cls in (("eval_obs", Obs), ("eval_act", Act)):
        with pytest.raises(MessageError, match=f"'{kind}' is retired") as exc:
            cls.decode(msgpack.packb({"v": 1, "kind": kind, "tick": 0}))
        assert exc.value.reason == "version"


# -- over the bus ----------------------------------------------------------------------------------
def replicated_spec(tmp_path, source, replicas: int, every: int, **world) -> str:
    text = source.read_text()
    for key, value in {"replicas": replicas, **world}.items():
        text, n = re.subn(rf"(?m)^{key} = \S+", f"{key} = {value}", text, count=1)
        if not n:
            text = text.replace("[world]\n", f"[world]\n{key} = {value}\n", 1)
    text = re.sub(r"(\[snapshots\]\s*\nevery = )\d+", rf"\g<1>{every}", text, count=1)
    path = tmp_path / f"{source.stem}-r{replicas}.toml"
    path.write_text(text)
    assert load_spec(path).world.replicas == replicas
    assert load_spec(path).snapshots.every == every
    return str(path)


@pytest.mark.multiprocess
def test_replicated_run_over_the_bus_equals_local_through_a_crash(tmp_path):
    """R = 3, a checkpoint every 2 episodes of each replica (6 of the run): agent 1 is killed
    mid-run, `up` restarts it, the world rolls back to the newest checkpoint; snapshots and
    episode log equal the in-process run's, byte for byte."""
    trace = ROOT / "deploy" / "specs" / "grid-paper-trace.toml"
    spec = replicated_spec(tmp_path, trace, 3, 2)
    common = ["--spec", spec, "--episodes", "36", "--seed", "2"]
    up = Up(tmp_path, "dist", *common, "--no-approximator")
    up.wait_episodes(14)
    time.sleep(0.05)
    up.child("agent-1").send_signal(signal.SIGKILL)
    assert up.finish() == 0, up.text()
    r = run_wolfpack("train", "--local", *common, "--run", "local", "--runs-dir", str(tmp_path),
                     "--no-progress", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    local = RunDir(tmp_path / "local")
    assert_same_snapshots(up.run, local)
    records = up.run.read_episodes()
    assert without_greedy(records) == without_greedy(local.read_episodes())
    assert sorted(rec["episode"] for rec in records) == list(range(36))
    assert {rec["replica"] for rec in records} == {0, 1, 2}
    assert sorted(p.name for p in up.run.agent_dir(0).glob("snapshot-e*")) == [
        f"snapshot-e{e:06d}.msgpack" for e in (6, 12, 18, 24, 30, 36)
    ]
    events = up.run.read_recoveries()
    (event,) = [e for e in events if e["cause"] == "agent 1 rejoined"]
    # rolled back to a checkpoint of the run (every 6 episodes) before its end: which one
    # depends on how far the run got before the kill landed (18 was seen at load 15)
    assert event["to_episode"] % 6 == 0 and 6 <= event["to_episode"] < 36, event


@pytest.mark.multiprocess
def test_replicated_arena_over_the_bus_equals_local(tmp_path):
    arena = ROOT / "deploy" / "specs" / "arena-paper.toml"
    spec = replicated_spec(tmp_path, arena, 2, 2, max_steps=150)
    common = ["--spec", spec, "--episodes", "8", "--seed", "1", "--runs-dir", str(tmp_path),
              "--no-progress"]  # fmt: skip
    r = run_wolfpack("up", *common, "--run", "dist", "--no-approximator",
                     "--listen", f"tcp/127.0.0.1:{free_port()}", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    r = run_wolfpack("train", "--local", *common, "--run", "local", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    dist, local = RunDir(tmp_path / "dist"), RunDir(tmp_path / "local")
    assert_same_snapshots(dist, local)
    assert without_greedy(dist.read_episodes()) == without_greedy(local.read_episodes())
    assert {rec["replica"] for rec in dist.read_episodes()} == {0, 1}


def test_replicas_in_the_spec_are_checked(tmp_path):
    with pytest.raises(ValueError, match=r"replicas must be in 1\.\.1024"):
        WorldConfig(replicas=0)
    assert WorldConfig(replicas=1) == WorldConfig()  # the default spelled out: same digest
    p = tmp_path / "s.toml"
    p.write_text(PAPER.read_text().replace("[world]\n", "[world]\nreplicas = 4\n", 1))
    spec = load_spec(p)
    assert spec.checkpoint_every == 4 * spec.snapshots.every
