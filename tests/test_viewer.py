"""The Rerun viewer: messages in, a recording out (read back with Rerun's own reader), and a
viewer on a real run over real Zenoh: recorded from tick 0 by `up --viewer`, attached late,
stopped and killed mid-run, fed garbage, none of which changes the run."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import msgpack
import numpy as np
import pytest
import rerun as rr
import rerun.chunk
import zenoh

from bus.approximation import Answer
from bus.keys import Keys
from bus.net import free_port
from bus.run import EpisodeEnd, History, Scene, SnapshotMsg, StateBatch, WorldState
from deploy.local import make_robots, train_local
from deploy.nodes import world_info
from deploy.progress import PLAIN_EVERY
from deploy.spec import load_spec
from storage.rundir import RunDir
from viewer import draw
from viewer.blueprint import blueprint
from viewer.bridge import ViewerBridge
from viewer.qtable import QTable
from viewer.worlds import drawing_for
from viewer.worlds.common import PATH_CHUNK, UNVISITED_CELL
from viewer.worlds.grid import HOME_CELL

import rrd
from conftest import PAPER, run_wolfpack
from test_distributed import assert_same_snapshots, client_session, train_locally

BLOCK = zenoh.CongestionControl.BLOCK
WORLD = {"map", "grid", "agents", "target", "paths/0", "paths/1", "paths/0/recent"}


def rollout(env, episodes: int, seed: int = 0) -> list[WorldState]:
    """``state`` messages of random-action episodes, as the world would publish them."""
    rng = np.random.default_rng(seed)
    out, tick = [], 0
    for ep in range(episodes):
        obs, step, rewards, done = env.reset(), 0, (0.0, 0.0), (False, False)
        while True:
            out.append(WorldState(tick, ep, step, "grid", obs, rewards, *done, env.frame()))
            tick += 1
            if any(done) or step == 60:
                break
            r = env.step([int(a) for a in rng.integers(0, 5, 2)])
            obs, rewards, done, step = (
                r.observation,
                r.rewards,
                (r.terminated, r.truncated),
                step + 1,
            )
    return out


def test_messages_become_the_entities_and_timelines_the_viewer_shows(tmp_path):
    spec = load_spec(PAPER.with_name("grid-paper-trace.toml")).with_overrides(episodes=60)
    trained = train_local(spec)
    env = spec.world.build(spec.world_seed())
    drawing = drawing_for("grid", env.layout.to_dict(), [0, 1], env.observation_space)
    out = tmp_path / "unit.rrd"
    rec = rr.RecordingStream("wolfpack", recording_id="unit")
    rec.set_sinks(rr.FileSink(str(out)))
    rec.send_blueprint(blueprint(drawing))
    drawing.log_static(rec)
    draw.log_series_styles(rec, [0, 1])
    states = rollout(env, 3)
    for k in range(0, len(states), 37):  # batches that straddle episodes
        draw.log_states(rec, drawing, states[k : k + 37])
    episodes = [EpisodeEnd(e, 60, (1.0, 0.0), False, 61 * e + 60, e == 2) for e in range(3)]
    draw.log_episodes(rec, [0, 1], episodes)
    cells = {}
    # the teammate holds the target (at (4, 4)) from its side: agent 0 left, agent 1 right
    holding = {0: (5, 4, 2), 1: (3, 4, 1)}
    for robot in trained.robots:
        i = robot.agent_id
        msg = SnapshotMsg(i, robot.learner.episodes, 1, robot.snapshot())
        draw.log_snapshot(rec, msg, robot.learner, tick=states[-1].tick)
        obs = (1, 1, 0, *holding[i]) if i == 0 else (*holding[i], 1, 1, 0)
        frame = {"cells": [list(obs[:2]), list(obs[3:5])], "grasps": [obs[2], obs[5]],
                 "target": [4, 4]}  # fmt: skip
        state = WorldState(states[-1].tick, 2, 5, "grid", obs, (0.0, 0.0), False, False, frame)
        draw.log_values(rec, drawing, i, robot.learner, state)
        cells[i] = drawing.value_map(i, robot.learner, state)
    answer = Answer("kernel", 1, ((2, 1, 0, 7, 1, 0),), ((3, 4),), 812.0)
    draw.log_answers(rec, drawing, [answer], 1, states[-1].tick)
    rec.flush()
    rec.disconnect()

    assert rrd.verify(out).returncode == 0, rrd.verify(out).stderr
    assert rerun.chunk.RrdReader(out).blueprints(), "the first-screen blueprint is stored"
    got = rrd.read(out)
    for name in WORLD:
        assert f"/world/{name}" in got, sorted(got)
    agents = got["/world/agents"]
    assert {"tick", "episode"} <= agents.timelines and "Points2D:positions" in agents.components
    positions = agents.column("Points2D:positions")
    assert len(positions) == len(states)
    for st, pos in zip(states, positions, strict=True):  # cell (x, y) drawn at (x-.5, H-y+.5)
        o = st.observation
        assert pos == [[o[0] - 0.5, 7 - o[1] + 0.5], [o[3] - 0.5, 7 - o[4] + 0.5]]
    labels = agents.column("Points2D:labels")
    assert labels[0] == ["0 free", "1 free"]
    # at each tick the two strips make the agent's whole path so far in that episode
    head = got["/world/paths/0"]
    heads = dict(zip(head.column("tick"), head.column("LineStrips2D:strips"), strict=True))
    recent = got["/world/paths/0/recent"].column("LineStrips2D:strips")
    assert len(heads) < len(states) / 8 and max(len(r[0]) for r in recent) == PATH_CHUNK
    for st, rest, pos in zip(states, recent, positions, strict=True):
        start = max(t for t in heads if t <= st.tick)
        path = heads[start][0] + rest[0][1:]
        assert len(path) == st.step + 1 and path[-1] == pytest.approx([pos[0][0] - 0.06, pos[0][1]])
        assert states[start - states[0].tick].episode == st.episode
    assert got["/world/target"].column("Points2D:labels")[0] == [""]
    assert got["/reward/1"].column("Scalars:scalars")[1:] == [[s.rewards[1]] for s in states[1:]]
    ret = got["/episode/return/0"]
    assert ret.timelines >= {"episode", "tick"} and ret.column("Scalars:scalars") == [[1.0]] * 3
    assert got["/episode/steps"].rows == 3 + 1  # the static style row and one per episode
    assert got["/episode/delivered"].column("Scalars:scalars") == [[0.0]] * 3
    for i in (0, 1):
        assert got[f"/learner/states/{i}"].column("Scalars:scalars") == [
            [float(trained.robots[i].learner.n_states)]
        ]
        img, origins, _, value_labels = cells[i]
        assert len(origins) > 10  # cells whose state (teammate holding) was visited
        for cx, cy in origins:  # each of them coloured by its value
            assert tuple(img[int(cy), int(cx)]) not in (UNVISITED_CELL, HOME_CELL)
        assert len({tuple(img[int(cy), int(cx)]) for cx, cy in origins}) > 5
        assert "Image:buffer" in got[f"/q/{i}/values"].components
        assert got[f"/q/{i}/policy"].column("Arrows2D:labels")[0] == value_labels
    assert got["/approximator/latency_ms/kernel"].column("Scalars:scalars") == [[0.812]]
    assert "answer" in got["/approximator/answers"].timelines


def test_a_draws_states_are_checked_at_once_and_bad_ones_dropped_one_by_one(tmp_path):
    """The viewer's draw of world/states batches (no bus: the batches are given): a clean
    draw's states checked once per column, a draw holding bad states checked state by state,
    each dropped with its reason, the others drawn; every drawn tick in the recording."""
    spec = load_spec(PAPER).with_overrides(episodes=2)
    env = spec.world.build(spec.world_seed())
    states = rollout(env, 2)
    out = tmp_path / "checks.rrd"
    rec = rr.RecordingStream("wolfpack", recording_id="checks")
    rec.set_sinks(rr.FileSink(str(out)))
    bridge = ViewerBridge(None, Keys("checks"), rec)  # its draw loop only: no session
    bridge.agents, bridge.state_space = [0, 1], env.state_space
    bridge.drawing = drawing_for("grid", env.layout.to_dict(), [0, 1], env.observation_space)

    def raw(st: WorldState, **change) -> bytes:
        m = msgpack.unpackb(st.encode())
        for k, v in change.items():
            m[k] = v
        return msgpack.packb(m)

    good = [s.encode() for s in states]
    bridge._take_states([StateBatch.pack(good[:50]), StateBatch.pack(good[50:90])])  # clean
    assert bridge.stats.ticks == 90 and bridge.drops.total == 0
    s = states
    bridge._take_states([
        StateBatch.pack([good[90], raw(s[91], observation=[99, 1, 0, 7, 1, 0]), good[92]]),
        StateBatch.pack([raw(s[93], frame={**s[93].frame, "cells": [[2, 1], [9, 1]]}),
                         raw(s[94], rewards=[0.0, 0.0, 0.0]), good[95], good[80], good[95]]),
        b"\xc1",  # not msgpack: the whole batch
        StateBatch.pack([raw(s[96], world="arena"), good[97]]),
        StateBatch.pack([good[98], raw(s[99], observation=[2, 1, 0])]),  # two widths
    ])  # fmt: skip
    assert bridge.drops.as_dict() == {
        "state/range": 3,  # outside the state space, three rewards, a short observation
        "state/frame": 2,  # a cell off the grid, an arena state in a grid run
        "state/stale-tick": 2,  # tick 80 after 95 (drawn already), 95 twice
        "state/malformed": 1,
    }
    drawn = [90, 92, 95, 97, 98]
    assert bridge.stats.ticks == 90 + len(drawn) and bridge.stats.last_tick == 98
    assert bridge.stats.missed == 98 - 89 - len(drawn)  # 91, 93, 94, 96 never drawn
    bridge._take_states([StateBatch.pack(good[100:])])  # clean again
    assert bridge.stats.ticks == len(states) - 5 and bridge.stats.last_tick == states[-1].tick
    assert bridge.stats.missed == 5  # and 99
    rec.flush()
    rec.disconnect()
    got = rrd.read(out)
    ticks = [*range(90), *drawn, *range(100, len(states))]
    o = {st.tick: st.observation for st in states}
    assert got["/world/agents"].column("Points2D:positions") == [
        [[o[t][0] - 0.5, 7 - o[t][1] + 0.5], [o[t][3] - 0.5, 7 - o[t][4] + 0.5]] for t in ticks
    ]  # (rows sorted by tick)
    assert got["/reward/0"].column("tick") == ticks
    assert got["/viewer/missed_ticks"].column("Scalars:scalars") == [[4.0], [5.0]]


def test_in_a_replicated_run_only_lane_0s_ticks_can_be_missed(tmp_path):
    """world/states carries lane 0's states; where lane 0 waits (at a checkpoint, or once
    the run has no episode left for it) there is nothing to draw: the viewer's count at the
    run's end is of lane 0's ticks (read from its episode summaries), not of every tick."""
    spec = load_spec(PAPER).with_overrides(episodes=2)
    env = spec.world.build(spec.world_seed())
    states = rollout(env, 2)[:20]
    rec = rr.RecordingStream("wolfpack", recording_id="lanes")
    rec.set_sinks(rr.FileSink(str(tmp_path / "lanes.rrd")))
    bridge = ViewerBridge(None, Keys("lanes"), rec)  # its draw loop only: no session
    bridge.agents, bridge.state_space, bridge._episodes_total = [0, 1], env.state_space, 4
    bridge.drawing = drawing_for("grid", env.layout.to_dict(), [0, 1], env.observation_space)
    bridge.stats.from_tick = 0
    good = [st.encode() for st in states]
    bridge._take_states([StateBatch.pack(good[:5]), StateBatch.pack(good[8:])])  # 5-7 lost
    # lane 0 plays ticks 0-9 and 10-19, lane 1 ticks 0-14 and 15-30, the run's last
    ends = [(0, 9, 9, False), (1, 14, 14, False), (0, 19, 9, False), (1, 30, 15, True)]
    records = tuple(EpisodeEnd(e, steps, (0.0, 0.0), False, tick, final, lane)
                    for e, (lane, tick, steps, final) in enumerate(ends))  # fmt: skip
    bridge._episodes(History((0, 1), 4, 4, 30, 0, 0, records))
    assert bridge._complete() is False  # the final snapshots have not come
    bridge._account_end()
    st = bridge.stats
    assert (st.ticks, st.missed, st.to_tick, st.last_tick) == (17, 3, 30, 19)
    rec.flush()
    rec.disconnect()


class ScriptedWorld:
    """What a viewer reads of a world, played from this test on a real Zenoh session:
    world/info, world/scene and world/history answered, world/states and world/history
    published, the world's bus/ messages; which states reach the viewer is the test's
    choice, as a lossy link's (DROP) or a late one's would be."""

    def __init__(self, z: zenoh.Session, keys: Keys, episodes: int) -> None:
        spec = load_spec(PAPER).with_overrides(episodes=episodes)
        self.env = spec.world.build(spec.world_seed())
        self.states = rollout(self.env, episodes)
        ends = [i for i, st in enumerate(self.states) if i + 1 == len(self.states)
                or self.states[i + 1].episode != st.episode]  # fmt: skip
        self.records = [EpisodeEnd(e, self.states[i].step, (1.0, -1.0), False, self.states[i].tick,
                                   e == episodes - 1).encode()
                        for e, i in enumerate(ends)]  # fmt: skip
        robots = make_robots(spec, self.env.n_actions, self.env.observation_space)
        self.snapshots = [SnapshotMsg(r.agent_id, episodes, 1, r.snapshot()) for r in robots]
        self.z, self.keys, self.episodes = z, keys, episodes
        self.finished, self.tick = 0, 0
        info = world_info(spec, self.env).encode()
        scene = Scene(run=keys.run, world="grid", agents=(0, 1),
                      state_space=self.env.state_space.to_dict(),
                      scene=self.env.scene()).encode()  # fmt: skip
        z.declare_queryable(keys.world_info, lambda q: q.reply(keys.world_info, info))
        z.declare_queryable(keys.world_scene, lambda q: q.reply(keys.world_scene, scene))
        z.declare_queryable(keys.world_history, self._on_history)
        self.token = z.liveliness().declare_token(keys.alive("world", 0))
        self.states_pub = z.declare_publisher(keys.world_states)

    def _page(self, first: int, upto: int) -> bytes:
        return History.pack(agents=[0, 1], episodes=self.episodes, finished=upto,
                            tick=self.tick, retained_from=0, first=first,
                            records=self.records[first:upto])  # fmt: skip

    def _on_history(self, q: zenoh.Query) -> None:
        since = min(int(q.parameters.get("since", "0")), self.finished)
        q.reply(self.keys.world_history, self._page(since, self.finished))

    def publish(self, ticks: range) -> None:
        """The states of ``ticks`` in one world/states batch, then the summaries of the
        episodes they end, as the world sends them."""
        self.tick = ticks[-1]
        self.states_pub.put(StateBatch.pack([self.states[t].encode() for t in ticks]))
        while (
            self.finished < self.episodes
            and EpisodeEnd.decode(self.records[self.finished]).tick <= ticks[-1]
        ):
            self.finished += 1
            self.z.put(self.keys.world_history, self._page(self.finished - 1, self.finished))

    def snapshot_all(self) -> None:
        for msg in self.snapshots:
            self.z.put(self.keys.snapshot(msg.agent), msg.encode())


def until(what, timeout: float = 60.0, step: float = 0.05) -> None:
    deadline = time.monotonic() + timeout
    while not what():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(step)


@pytest.mark.multiprocess
@pytest.mark.parametrize("tail", ["late", "lost"])
def test_a_viewer_started_with_the_run_draws_every_tick_or_counts_it_missed(tmp_path, router, tail):
    """Ticks lost at the start, in the middle and at the end of a run (a DROP publication
    the router or a full queue threw away) are counted missed, and the final ticks still in
    flight when the viewer is stopped (``wolfpack up`` stops it once the world has left) are
    waited for and drawn: ticks drawn + missed == the run's ticks, whenever its states come."""
    keys, episodes = Keys(f"acct-{tail}"), 3
    rec = rr.RecordingStream("wolfpack", recording_id=tail)
    rec.set_sinks(rr.FileSink(str(tmp_path / "acct.rrd")))
    with client_session(router) as z, client_session(router) as zv:
        world = ScriptedWorld(z, keys, episodes)
        n = len(world.states)
        bridge = ViewerBridge(zv, keys, rec, ident=tail, exit_at_end=False,
                              grace=30.0 if tail == "late" else 1.0)  # fmt: skip
        stop = threading.Event()
        viewer = threading.Thread(target=bridge.run, args=(stop,))
        viewer.start()
        try:
            until(
                lambda: (
                    bridge.stats.from_tick is not None and world.states_pub.matching_status.matching
                )
            )
            assert bridge.stats.from_tick == 0  # attached before the first tick
            batches = [range(a, min(a + 20, n)) for a in range(0, n, 20)]
            lost = {0, len(batches) // 2}  # the first batch, one in the middle ...
            lost |= {len(batches) - 1} if tail == "lost" else set()  # ... and the last
            for k, ticks in enumerate(batches[:-1]):
                if k in lost:
                    world.tick = ticks[-1]  # the world went on; its states never came
                    continue
                world.publish(ticks)
            world.snapshot_all()
            drawn_before = batches[-2][-1]
            until(lambda: bridge.stats.last_tick == drawn_before and bridge.stats.snapshots == 2)
            # agent 0's next snapshot lost on the way: the one after it shows the jump
            third = world.snapshots[0]
            third = SnapshotMsg(third.agent, third.episode, 3, third.data)
            z.put(keys.snapshot(third.agent), third.encode())
            until(lambda: bridge.stats.snapshots == 3)
            assert bridge.stats.snapshots_missed == 1
            final = batches[-1]  # the final summary comes, its states late or never
            world.tick, world.finished = final[-1], episodes - 1
            z.put(keys.world_history, world._page(episodes - 1, episodes))
            until(lambda: bridge.stats.episodes == episodes)
            stop.set()  # as `up` stops its viewer: the world has left
            if tail == "late":
                time.sleep(0.3)
                world.states_pub.put(StateBatch.pack([world.states[t].encode() for t in final]))
            viewer.join(60)
            assert not viewer.is_alive()
        finally:
            stop.set()
            viewer.join(60)
    rec.flush()
    rec.disconnect()
    st = bridge.stats
    missed = sum(len(batches[k]) for k in lost)
    assert st.ticks + st.missed == n, (st.ticks, st.missed, n)
    assert (st.from_tick, st.to_tick, st.episodes) == (0, n - 1, episodes)
    assert st.missed == missed and st.first_tick == batches[1][0]
    assert st.last_tick == (batches[-2][-1] if tail == "lost" else n - 1)
    got = rrd.read(tmp_path / "acct.rrd")
    assert len(got["/world/agents"].column("Points2D:positions")) == st.ticks
    assert got["/viewer/missed_ticks"].column("Scalars:scalars")[-1] == [float(missed)]


@pytest.mark.multiprocess
def test_up_with_viewer_records_every_tick_and_writes_the_report(tmp_path):
    """`make demo`'s command (`up --viewer`, progress on) with its output through pipes, as
    a CI log captures it: the recording accounts for every tick, the progress is plain
    lines, a few, not a bar redrawn before every child's log line."""
    t0 = time.monotonic()
    port = free_port()
    r = run_wolfpack(
        "up", "--spec", str(PAPER), "--episodes", "20", "--seed", "4", "--run", "rec",
        "--runs-dir", str(tmp_path), "--listen", f"tcp/127.0.0.1:{port}",
        "--no-approximator", "--viewer", cwd=tmp_path,
    )  # fmt: skip
    elapsed = time.monotonic() - t0
    assert r.returncode == 0, r.stdout + r.stderr
    print(f"up --viewer: {elapsed:.1f} s")
    progress = [ln for ln in r.stderr.splitlines() if ln.startswith("rec: ")]
    assert "\r" not in r.stderr and "\x1b" not in r.stderr, r.stderr[-2000:]
    assert progress and progress[-1].startswith("rec: 20/20 ep (100%), ret "), r.stderr
    assert len(progress) <= 2 + elapsed / PLAIN_EVERY, progress
    children = [ln for ln in r.stdout.splitlines() if ln.startswith(("[world]", "[agent-"))]
    assert len(children) > 2 * len(progress), r.stdout
    run = RunDir(tmp_path / "rec")
    assert_same_snapshots(run, train_locally(tmp_path, "rec-local", 20, 4))  # unchanged
    report = json.loads((run.path / "report.json").read_text())
    stats = json.loads((run.path / "viewer-0.stats.json").read_text())
    ticks = report["bus"]["ticks"]
    # started before tick 0, it answers for every tick of the run: drawn, or counted missed
    assert (stats["from_tick"], stats["to_tick"]) == (0, ticks - 1)
    assert stats["ticks"] + stats["missed"] == ticks and stats["ticks"] > 0, stats
    assert stats["episodes"] == 20
    # two agents' snapshots after episodes 10 and 20 (published with DROP, one of the middle
    # ones may be lost under load: counted missed; the final ones are asked for again)
    assert stats["snapshots"] + stats["snapshots_missed"] == 4 and stats["drops"] == {}
    out = run.path / "run.rrd"
    assert rrd.verify(out).returncode == 0
    got = rrd.read(out)
    assert len(got["/world/agents"].column("Points2D:positions")) == stats["ticks"]
    assert got["/episode/steps"].column("Scalars:scalars") == [
        [float(e["steps"])] for e in run.read_episodes()
    ]
    drawn = 0
    for i in (0, 1):
        states = got[f"/learner/states/{i}"]  # snapshots after episodes 10 and 20
        # (the order of rows follows the file's chunks, which rrd merge may reorder)
        episodes = sorted(states.column("episode"))
        assert episodes in ([9, 19], [19]), episodes
        drawn += len(episodes)
    assert drawn == stats["snapshots"]
    md = (run.path / "report.md").read_text()
    for png in ("learning.png", "greedy-path.png"):
        assert f"]({png})" in md and (run.path / png).stat().st_size > 10_000
    assert "run.rrd" in md and "report.md" in r.stdout


def _viewer(procs, name, run, endpoint, tmp_path, *extra):
    return procs.start(
        name, "viewer", "--run", run, "--connect", endpoint, "--id", name,
        "--runs-dir", str(tmp_path), "--save", str(tmp_path / f"{name}.rrd"), *extra,
    )  # fmt: skip


GARBAGE = {  # what one burst of garbage makes a viewer drop, by kind: (what)/(reason)
    **{f"{what}/{reason}": n for what in ("state", "history", "snapshot", "answer")
       for reason, n in (("malformed", 2), ("version", 1))},
    "state/range": 1,
    "state/frame": 1,
}  # fmt: skip


def _burst(z: zenoh.Session, run: str) -> None:
    """Garbage on every key the viewer reads, from a foreign client (``GARBAGE`` counts it)."""
    root = f"wolfpack/{run}"
    frame = {"cells": [[2, 1], [7, 1]], "grasps": [0, 0], "target": [4, 4]}
    good_state = WorldState(1, 0, 0, "grid", (2, 1, 0, 7, 1, 0), (0.0, 0.0), False, False, frame)
    for key in ("world/states", "world/history", "agent/0/snapshot", "approximator/answers"):
        for payload in (b"\xc1", msgpack.packb({"v": 9, "kind": "state"}), b"x" * 70_000):
            z.put(f"{root}/{key}", payload, congestion_control=BLOCK)  # a burst, not lost
    bad = msgpack.unpackb(good_state.encode())
    bad["observation"] = [99, 1, 0, 7, 1, 0]  # outside the grid
    off = msgpack.unpackb(good_state.encode())
    off["frame"]["cells"] = [[2, 1], [9, 1]]  # a frame off the grid
    batch = StateBatch.pack([msgpack.packb(bad), msgpack.packb(off)])
    z.put(f"{root}/world/states", batch, congestion_control=BLOCK)


def slow_spec(tmp_path):
    """The paper's grid with epsilon kept at 0.7: episodes stay long (about 350 steps), so
    viewers can be stopped and killed between episodes (the late viewer's checks hold the
    run as long as they need)."""
    text = PAPER.read_text().replace("epsilon_decay = 0.5", "epsilon_decay = 1.0")
    text = text.replace("every = 10 ", "every = 5 ")
    assert "epsilon_decay = 1.0" in text and "every = 5 " in text
    path = tmp_path / "slow.toml"
    path.write_text(text)
    return path


STOP_AT_MOST = 3.0
"""Seconds a held agent stays stopped at a time: a stop near Zenoh's 10 s lease (the router's,
by which the agent's side judges the link once resumed) makes the agent drop its link and
rejoin, and the run roll back (measured: after 15 s stopped, at once on SIGCONT)."""


def hold_until(agent, moved: threading.Event, done, timeout: float, on_stop=None) -> bool:
    """Hold the run until ``done()`` (True) or ``timeout`` s (False): ``agent`` stopped, so the
    lockstep waits for its action (the world resends the observation and answers queries),
    for at most STOP_AT_MOST s at a time, then let go until the world has moved on (``moved``:
    a newer world/states batch); ``on_stop()`` each time it has just been stopped."""
    deadline = time.monotonic() + timeout
    while True:
        os.kill(agent.pid, signal.SIGSTOP)
        try:
            if on_stop is not None:
                on_stop()
            until = min(deadline, time.monotonic() + STOP_AT_MOST)
            while not done():
                if time.monotonic() > until:
                    break
                time.sleep(0.1)
            else:
                return True
        finally:
            moved.clear()
            os.kill(agent.pid, signal.SIGCONT)
        if time.monotonic() > deadline:
            return False
        moved.wait(10.0)


def wait_token(z, key: str, timeout: float = 180) -> None:
    """Until the liveliness token ``key`` is there (a viewer loading Rerun beside other tests
    on two loaded cores took over 30 s to declare its own)."""
    deadline = time.monotonic() + timeout
    while not any(r.ok is not None for r in z.liveliness().get(key, timeout=1.0)):
        assert time.monotonic() < deadline, f"no {key}"
        time.sleep(0.1)


def logged(procs, name: str, texts) -> bool:
    """Whether process ``name``'s log shows every one of ``texts``; it must be running."""
    log = procs.log(name)
    assert dict(procs.procs)[name].poll() is None, f"{name} exited:\n{log}"
    return all(t in log for t in texts)


@pytest.mark.multiprocess
def test_late_stopped_killed_and_flooded_viewers_change_nothing(tmp_path, procs, router):
    run, episodes, seed = "watched", 40, 5  # the checks are done by episode 12 or so
    spec = str(slow_spec(tmp_path))
    common = ["--run", run, "--runs-dir", str(tmp_path), "--connect", router]
    stopped = _viewer(procs, "stopped", run, router, tmp_path, "--exit-at-end")
    killed = _viewer(procs, "killed", run, router, tmp_path, "--exit-at-end")
    with client_session(router) as z:  # both subscribed before the first tick
        for name in ("stopped", "killed"):
            wait_token(z, f"wolfpack/{run}/alive/viewer/{name}")
    world = procs.start("world", "world", "--spec", spec, "--seed", str(seed), "--episodes",
                        str(episodes), *common)  # fmt: skip
    agents = [procs.start(f"agent-{i}", "agent", "--id", str(i), *common) for i in (0, 1)]
    seen: list[int] = []
    progressed = threading.Condition()
    moved = threading.Event()

    def on_episode(sample):
        with progressed:
            seen.append(msgpack.unpackb(sample.payload.to_bytes())["episode"])
            progressed.notify_all()

    def wait_episode(n: int, timeout: float = 60) -> None:
        with progressed:
            ok = progressed.wait_for(lambda: seen and seen[-1] >= n, timeout)
        assert ok, f"episode {n} not reached: {seen[-1:]}\n{procs.log('world')}"

    with client_session(router) as z:
        z.declare_subscriber(f"wolfpack/{run}/world/episode", on_episode)
        world_states, remote = f"wolfpack/{run}/world/states", zenoh.Locality.REMOTE
        z.declare_subscriber(world_states, lambda _: moved.set(), allowed_origin=remote)
        wait_episode(2)
        os.kill(stopped.pid, signal.SIGSTOP)  # hung: its socket is never read again
        wait_episode(5)
        os.kill(killed.pid, signal.SIGKILL)
        wait_episode(6)
        _viewer(procs, "late", run, router, tmp_path, "--exit-at-end")
        # The run held while the late viewer loads and attaches: on a loaded machine a viewer
        # needs seconds of CPU to start while the lockstep hardly slows (at load 14 the run
        # ended first, 4 times in 5).  It draws once it has logged what it found.
        started = ["viewer late: grid world"]
        assert hold_until(agents[1], moved, lambda: logged(procs, "late", started), 120)
        # a client of any language can ask for the history (the README's contract)
        replies = list(z.get(f"wolfpack/{run}/world/history?since=2", timeout=5.0))
        assert replies, "no reply on world/history"
        page = msgpack.unpackb(replies[0].ok.payload.to_bytes())
        assert page["kind"] == "history" and page["first"] == 2 and page["finished"] >= 7
        assert [e["episode"] for e in page["records"]][:5] == [2, 3, 4, 5, 6]
        attached_after = page["records"][4]["tick"]  # episode 6 ended: it subscribed later
        assert page["agents"] == [0, 1] and page["episodes"] == episodes
        bursts = 0

        def burst() -> None:
            nonlocal bursts
            _burst(z, run)
            bursts += 1

        for _ in range(3):  # among the run's own traffic, apart (a link may miss a lease)
            burst()
            time.sleep(0.3)
        assert world.poll() is None and seen[-1] < episodes - 1, "the run ended before the checks"
        # Among the run's traffic a burst may never reach the viewer: its ring channels keep
        # the newest samples, and a viewer starved for a few seconds finds the run's newer
        # states and snapshots there instead (seen at load 13).  What it never read it can
        # neither count nor draw.  With the run held, only garbage comes on those keys: burst
        # until the viewer has logged a drop of every kind (a kind's first drops are logged).
        warned = [f"[{kind} #" for kind in GARBAGE]
        ok = hold_until(agents[1], moved, lambda: logged(procs, "late", warned), 60, burst)
        assert ok, [t for t in warned if t not in procs.log("late")]
        codes = {n: procs.wait(n, 120) for n in ("world", "agent-0", "agent-1")}
        assert codes == {"world": 0, "agent-0": 0, "agent-1": 0}, procs.log("world")
        assert procs.wait("late", 30) == 0, procs.log("late")
    os.kill(stopped.pid, signal.SIGCONT)
    stopped.send_signal(signal.SIGTERM)  # resumed, then asked to stop: closes its recording
    assert procs.wait("stopped", 30) == 0, procs.log("stopped")
    assert killed.wait(5) == -signal.SIGKILL

    # the run is exactly what it is without any viewer
    r = run_wolfpack("train", "--local", "--spec", spec, "--episodes", str(episodes), "--seed",
                     str(seed), "--run", "alone", "--runs-dir", str(tmp_path), "--no-progress",
                     cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert_same_snapshots(RunDir(tmp_path / run), RunDir(tmp_path / "alone"))

    stats = json.loads((tmp_path / run / "viewer-late.stats.json").read_text())
    assert stats["episodes"] == episodes and stats["first_tick"] > attached_after
    # every kind of garbage dropped with its reason, at most once per message sent, and
    # nothing else: none of the run's own messages
    drops = stats["drops"]
    assert sorted(drops) == sorted(GARBAGE), drops
    for kind, n in GARBAGE.items():
        assert 1 <= drops[kind] <= n * bursts, (kind, drops, bursts)
    got = rrd.read(tmp_path / "late.rrd")
    # the whole episode history, although it attached after episode 6 ...
    assert got["/episode/steps"].rows == episodes + 1
    assert got["/episode/steps"].column("episode") == list(range(episodes))
    # ... and the world from its first tick on (rows sorted by tick: no garbage state, tick 1)
    assert got["/world/agents"].column("tick")[0] == stats["first_tick"]
    for name in ("late", "stopped"):
        assert rrd.verify(tmp_path / f"{name}.rrd").returncode == 0, name


@pytest.mark.parametrize("sinks", [[], ["--connect-viewer", "http://x"]], ids=["none", "bad"])
def test_viewer_arguments_are_checked(tmp_path, sinks, request):
    ports = ["--web-port", str(free_port()), "--grpc-port", str(free_port())]
    # bad sinks are refused before the bus is tried; good ones start once the bus is reached
    # (an unreachable one is named first: tests/test_lifecycle.py), so: a router, no world
    connect = f"tcp/127.0.0.1:{free_port()}" if sinks else request.getfixturevalue("router")
    r = run_wolfpack("viewer", "--run", "r", "--exit-at-end", "--join-timeout", "1", "--connect",
                     connect, *ports, *sinks, cwd=tmp_path)  # fmt: skip
    if sinks:
        assert r.returncode == 2 and "rerun+http://" in r.stderr
    else:  # no sink: it serves the web viewer, and says where; no world: a clear error
        assert r.returncode == 1 and "web viewer: http://127.0.0.1:" in r.stdout
        assert "no valid reply on wolfpack/r/world/info within 1s" in r.stderr, r.stderr


def test_the_viewers_q_table_reads_a_snapshot_as_the_learner_does():
    spec = load_spec(PAPER.with_name("grid-paper-trace.toml")).with_overrides(episodes=30)
    for robot in train_local(spec).robots:
        table, learner = QTable(robot.snapshot()), robot.learner
        assert table.n_states == learner.n_states and table.epsilon == learner.epsilon
        for s in learner.states():
            assert table.has_state(s)
            assert table.greedy_action(s) == learner.greedy_action(s)  # eq. 26, its tie-breaks
            assert list(table.q_values(s)) == list(learner.q_values(s))
        assert not table.has_state(-1) and table.greedy_action(-1) == learner.greedy_action(-1)
