"""The world interface (world.base.World), held for every world kind; and what viewers get
of it over the bus (world/scene, world/state version 2)."""

from __future__ import annotations

import json
import random
import threading
import time

import msgpack
import pytest

from deploy.spec import load_spec
from world.base import STEP_LIMIT, World
from world.episodes import Lockstep

from conftest import PAPER
from test_distributed import client_session

SPECS = {"grid": PAPER, "arena": PAPER.parent / "arena-paper.toml"}


def build(kind: str, seed: int = 0) -> World:
    spec = load_spec(SPECS[kind])
    return spec.world.build(spec.world_seed() + seed)


def plain(value):
    """msgpack, then JSON, round trip: what a viewer in another language would get."""
    via_msgpack = msgpack.unpackb(msgpack.packb(value), strict_map_key=True)
    assert json.loads(json.dumps(via_msgpack)) == via_msgpack
    return via_msgpack


@pytest.mark.parametrize("kind", SPECS)
def test_a_worlds_layout_files_fail_with_clear_errors(kind, tmp_path):
    """The one loader of layout files (world/layout_files.py) for each world: an unknown
    built-in, a missing file and bad TOML each say what and where."""
    from world.arena import load_arena
    from world.grid import load_layout

    load, what = {"grid": (load_layout, "layout"), "arena": (load_arena, "arena layout")}[kind]
    with pytest.raises(FileNotFoundError, match=f"no built-in {what} 'nope'; built-ins: "):
        load("nope")
    with pytest.raises(FileNotFoundError, match=f"{what} file not found: .*missing\\.toml"):
        load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("width = [1800, \n")
    with pytest.raises(ValueError, match=f"{what} file .*bad\\.toml"):
        load(bad)


@pytest.mark.parametrize("kind", SPECS)
def test_a_world_keeps_the_interface(kind):
    env = build(kind)
    assert env.kind == kind and env.n_actions == len(env.action_names) >= 2
    rng = random.Random(0)
    joint = env.reset()
    assert env.state_space.index(joint) >= 0 and env.outcome is None and env.steps == 0
    per = env.observations()
    assert len(per) == env.n_agents
    for o in per:
        assert 0 <= env.observation_space.index(o) < env.observation_space.size
    scene = env.scene()
    assert plain(scene) == scene and scene["kind"] == kind
    ended = 0
    for _ in range(3 * env.max_steps):
        res = env.step([rng.randrange(env.n_actions) for _ in range(env.n_agents)])
        assert len(res.rewards) == len(res.observations) == env.n_agents
        env.state_space.index(res.observation)
        for o in res.observations:
            env.observation_space.index(o)
        frame = env.frame()
        assert plain(frame) == frame
        assert env.steps <= env.max_steps
        if res.terminated or res.truncated:
            assert env.outcome is not None
            assert res.truncated == (env.outcome == STEP_LIMIT) != res.terminated
            assert res.terminated == (env.outcome != STEP_LIMIT)
            assert not res.truncated or env.steps == env.max_steps
            ended += 1
            env.reset()
        else:
            assert env.outcome is None
    assert ended >= 2
    with pytest.raises(ValueError):
        env.step([0] * (env.n_agents + 1))


@pytest.mark.parametrize("kind", SPECS)
def test_evaluation_starts_are_named_and_usable(kind):
    env = build(kind)
    sets = env.evaluation_starts()
    assert sets and all(isinstance(name, str) and starts for name, starts in sets.items())
    assert env.reference_start() == next(iter(sets.values()))[0]
    assert plain([list(pose) for pose in env.reference_start()])
    for starts in sets.values():
        for start in starts[:5]:
            assert len(start) == env.n_agents
            a = env.reset(start)
            assert env.reset(start) == a  # a start fixes the episode's first observation


@pytest.mark.parametrize("kind", SPECS)
def test_lockstep_gives_each_agent_its_own_observation(kind):
    env = build(kind)
    loop = Lockstep(env, 2)
    rng = random.Random(1)
    while not loop.finished:
        views = loop.views()
        assert [v.observation[0] for v in views] == list(env.observations())  # lane 0
        env.state_space.index(loop.observation)  # the joint observation, for viewers
        nil = loop.expected_nil()[0]
        acts = [(None if nil else rng.randrange(env.n_actions),) for _ in views]
        loop.advance(acts)


def test_grid_starts_are_every_bottom_row_assignment():
    env = build("grid")
    sets = env.evaluation_starts()
    assert list(sets) == ["layout", "bottom-row"]
    assert sets["layout"] == (((2, 1), (7, 1)),)
    assert len(sets["bottom-row"]) == 8 * 7 == len(set(sets["bottom-row"]))
    assert env.optimal_steps() == env.optimal_steps(((2, 1), (7, 1))) == 11
    env.reset()
    assert env.frame() == {"cells": [[2, 1], [7, 1]], "grasps": [0, 0], "target": [4, 4]}


@pytest.mark.multiprocess
def test_a_viewer_reads_scene_and_state_from_the_readme_contract(tmp_path, procs, router):
    """A plain zenoh + msgpack client, as the README's contract describes it."""
    run, root = "viewed", "wolfpack/viewed"
    procs.start("world", "world", "--spec", str(PAPER), "--episodes", "2", "--run", run,
                "--runs-dir", str(tmp_path), "--connect", router)  # fmt: skip
    states: list[dict] = []
    last = threading.Event()
    with client_session(router) as z:

        def on_state(sample):
            m = msgpack.unpackb(sample.payload.to_bytes())
            states.append(m)
            if m["episode"] == 1 and (m["terminated"] or m["truncated"]):
                last.set()

        z.declare_subscriber(f"{root}/world/state", on_state)
        scene = None
        deadline = time.monotonic() + 30
        while scene is None and time.monotonic() < deadline:
            for reply in z.get(f"{root}/world/scene", timeout=2.0):
                if reply.ok is not None:
                    scene = msgpack.unpackb(reply.ok.payload.to_bytes())
        assert scene is not None, procs.log("world")
        for i in (0, 1):
            procs.start(f"agent-{i}", "agent", "--id", str(i), "--run", run, "--runs-dir",
                        str(tmp_path), "--connect", router)  # fmt: skip
        assert last.wait(60), procs.log("world")
    assert procs.wait("world", 30) == 0, procs.log("world")
    assert (scene["v"], scene["kind"], scene["world"], scene["agents"]) == (
        1,
        "scene",
        "grid",
        [0, 1],
    )
    assert scene["state_space"] == {"low": [1, 1, 0] * 2, "high": [8, 7, 2] * 2}
    assert scene["scene"]["obstacles"] == [[2, 6], [3, 3], [3, 6], [4, 6], [7, 4]]
    assert scene["scene"]["home_row"] == 7 and scene["scene"]["kind"] == "grid"
    assert states and all(m["v"] == 2 and m["kind"] == "state" for m in states)
    assert all(m["world"] == "grid" for m in states)
    ticks = [m["tick"] for m in states]
    assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)
    for m in states:
        obs, f = m["observation"], m["frame"]
        assert f["cells"] == [[obs[0], obs[1]], [obs[3], obs[4]]]
        assert f["grasps"] == [obs[2], obs[5]]
        assert len(f["target"]) == 2 and len(m["rewards"]) == 2
