"""The arena's drawing in the Rerun viewer: room, goal, robots with heading, rays coloured by
reading, box, paths, value maps, read back with Rerun's reader; and a real arena run
recorded by `up --viewer`."""

from __future__ import annotations

import json
import math
import random

import pytest
import rerun as rr
import rerun.chunk

from bus.net import free_port
from bus.run import SnapshotMsg, WorldState
from deploy.local import make_robots, run_episodes
from deploy.spec import load_spec
from storage.rundir import RunDir
from viewer import draw
from viewer.blueprint import blueprint
from viewer.worlds import drawing_for
from viewer.worlds.arena import READING_COLORS, ArenaDrawing

import rrd
from conftest import ROOT, run_wolfpack

SPEC = ROOT / "deploy" / "specs" / "arena-paper.toml"


def arena_states(env, episodes: int, seed: int = 0) -> list[WorldState]:
    """``state`` messages of random-action arena episodes, as the world publishes them."""
    rng = random.Random(seed)
    out, tick = [], 0
    for ep in range(episodes):
        obs, rewards, done = env.reset(episode=ep), (0.0, 0.0), (False, False)
        while True:
            frame = env.frame()
            out.append(WorldState(tick, ep, env.steps, "arena", obs, rewards, *done, frame))
            tick += 1
            if any(done):
                break
            r = env.step([rng.randrange(4), rng.randrange(4)])
            obs, rewards, done = r.observation, r.rewards, (r.terminated, r.truncated)
    return out


def test_the_arena_is_drawn_from_its_scene_and_frames(tmp_path):
    spec = load_spec(SPEC)
    env = spec.world.build(spec.world_seed())
    drawing = drawing_for("arena", env.scene(), [0, 1], env.observation_space)
    assert isinstance(drawing, ArenaDrawing)
    out = tmp_path / "arena.rrd"
    rec = rr.RecordingStream("wolfpack", recording_id="arena")
    rec.set_sinks(rr.FileSink(str(out)))
    rec.send_blueprint(blueprint(drawing))
    drawing.log_static(rec)
    draw.log_series_styles(rec, [0, 1])
    states = arena_states(env, 3)
    for s in states:
        drawing.check(s)
    for k in range(0, len(states), 29):
        draw.log_states(rec, drawing, states[k : k + 29])
    # value maps from a short training's Q-tables
    trained = spec.with_overrides(episodes=30)
    tenv = trained.world.build(trained.world_seed())
    robots = make_robots(trained, tenv.n_actions, tenv.observation_space)
    run_episodes(tenv, robots, 30)
    covered = []
    for robot in robots:
        msg = SnapshotMsg(robot.agent_id, robot.learner.episodes, 1, robot.snapshot())
        draw.log_snapshot(rec, msg, robot.learner, tick=states[-1].tick)
        # the state robot 0 was in at the start of the first training episode
        tenv.reset(episode=0)
        first = WorldState(states[-1].tick, 2, 0, "arena", tenv.observations()[0], (0.0, 0.0),
                           False, False, tenv.frame())  # fmt: skip
        draw.log_values(rec, drawing, robot.agent_id, robot.learner, first)
        covered.append(drawing.value_map(robot.agent_id, robot.learner, first))
    rec.flush()
    rec.disconnect()

    assert rrd.verify(out).returncode == 0
    assert rerun.chunk.RrdReader(out).blueprints()
    got = rrd.read(out)
    for name in ("room", "goal", "agents", "headings", "rays/0", "rays/1", "box", "paths/0",
                 "paths/1/recent"):  # fmt: skip
        assert f"/world/{name}" in got, sorted(got)
    room = got["/world/room"]
    assert room.static and room.rows >= 1
    positions = got["/world/agents"].column("Points2D:positions")
    assert len(positions) == len(states)
    for st, pos in zip(states, positions, strict=True):  # mm, y drawn downwards
        for (x, y, _), p in zip(st.frame["robots"], pos, strict=True):
            assert p == pytest.approx([x, 3000.0 - y], abs=1e-2)
    headings = got["/world/headings"].column("Arrows2D:vectors")
    h0 = states[0].frame["robots"][0][2]
    assert headings[0][0] == pytest.approx(
        [65 * math.cos(math.radians(h0)), -65 * math.sin(math.radians(h0))], abs=1e-2
    )
    rays = got["/world/rays/0"]
    strips = rays.column("LineStrips2D:strips")
    colors = rays.column("LineStrips2D:colors")
    assert len(strips) == len(states) and all(len(s) == 5 for s in strips)
    packed = {
        (r << 24) | (g << 16) | (b << 8) | 255: k for k, (r, g, b) in enumerate(READING_COLORS)
    }
    for st, cs, ss in zip(states, colors, strips, strict=True):
        assert [packed[c] for c in cs] == st.frame["readings"][0]  # coloured by reading
        for (a, b), mm in zip(ss, st.frame["ranges"][0], strict=True):
            length = math.dist(a, b)
            assert length == pytest.approx(300.0 if mm < 0 else mm, abs=1e-2)
    labels = got["/world/box"].column("LineStrips2D:labels")
    assert labels[0] == ["box"] and len(labels) == len(states)
    assert "Image:buffer" in got["/q/0/values"].components
    assert sum(len(c[1]) for c in covered) >= 1  # the first state is a visited one


def test_check_refuses_frames_that_are_not_the_arenas():
    spec = load_spec(SPEC)
    env = spec.world.build(spec.world_seed())
    drawing = ArenaDrawing(env.scene(), [0, 1], env.observation_space)
    env.reset(episode=0)
    good = WorldState(0, 0, 0, "arena", env.observations()[0], (0.0, 0.0), False, False,
                      env.frame())  # fmt: skip
    drawing.check(good)

    def bad(**frame):
        f = {**env.frame(), **frame}
        st = WorldState(0, 0, 0, "arena", good.observation, (0.0, 0.0), False, False, f)
        with pytest.raises(ValueError):
            drawing.check(st)

    bad(robots=[[1.0, 2.0, 3.0]])
    bad(robots=[[1e6, 2.0, 3.0], [1.0, 2.0, 3.0]])
    bad(readings=[[0, 1, 2, 3, 0], [0, 0, 0, 0, 0]])
    bad(ranges=[[1.0] * 4, [1.0] * 5])
    bad(grasps=[0, 5])
    bad(carrying=1)
    with pytest.raises(ValueError, match="grid"):
        drawing.check(WorldState(0, 0, 0, "grid", good.observation, (0.0, 0.0), False, False,
                                 env.frame()))  # fmt: skip
    with pytest.raises(ValueError, match="arena scene"):
        ArenaDrawing({"width": 1}, [0, 1], env.observation_space)


@pytest.mark.multiprocess
def test_up_with_viewer_records_an_arena_run(tmp_path):
    r = run_wolfpack(
        "up", "--spec", str(SPEC), "--episodes", "10", "--seed", "2", "--run", "arena-rec",
        "--runs-dir", str(tmp_path), "--listen", f"tcp/127.0.0.1:{free_port()}",
        "--no-progress", "--no-approximator", "--viewer", cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    run = RunDir(tmp_path / "arena-rec")
    stats = json.loads((run.path / "viewer-0.stats.json").read_text())
    report = json.loads((run.path / "report.json").read_text())
    ticks = report["bus"]["ticks"]  # every one drawn, or counted missed
    assert (stats["from_tick"], stats["to_tick"]) == (0, ticks - 1)
    assert stats["ticks"] + stats["missed"] == ticks and stats["ticks"] > 0, stats
    assert stats["drops"] == {}
    got = rrd.read(run.path / "run.rrd")
    assert len(got["/world/agents"].column("tick")) == stats["ticks"] > 0
    assert len(got["/world/rays/1"].column("tick")) == stats["ticks"]
    assert "/world/room" in got and "/q/0/values" in got
