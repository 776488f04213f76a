"""Real processes over real Zenoh sessions: determinism, a foreign client, bad input,
failures, shutdown."""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import subprocess
import threading
import time
import zlib

import msgpack
import numpy as np
import psutil
import pytest
import zenoh

from bus.net import free_port, wait_for_port
from deploy.local import train_local
from deploy.spec import load_spec
from storage.rundir import RunDir

from conftest import PAPER, run_wolfpack, sigint_default, wolfpack_argv


def client_session(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def train_locally(tmp_path, name, episodes, seed):
    """The run directory `wolfpack train --local --spec PAPER --episodes N --seed S --run NAME`
    leaves, made by the function it calls, in this process (no interpreter to start: 1.5 s of
    CPU less each; the command itself is test_training.py's)."""
    spec = load_spec(PAPER).with_overrides(episodes=episodes, seed=seed, name=name)
    run_dir = RunDir(tmp_path / name)
    train_local(spec, run_dir)
    return run_dir


def assert_same_snapshots(a: RunDir, b: RunDir, agents: int = 2) -> None:
    for i in range(agents):
        names_a = sorted(p.name for p in a.agent_dir(i).glob("snapshot*.msgpack"))
        names_b = sorted(p.name for p in b.agent_dir(i).glob("snapshot*.msgpack"))
        assert names_a == names_b and names_a
        for name in names_a:
            assert (a.agent_dir(i) / name).read_bytes() == (b.agent_dir(i) / name).read_bytes()


def assert_clean_world(stats: dict) -> None:
    """No act was dropped or repeated except the answers to the world's own resends (under
    load a resent observation is answered again, arriving while its tick is current or
    just after: a duplicate or a stale tick, at most one per resend)."""
    drops = dict(stats["drops"])
    echoes = drops.pop("act/stale-tick", 0) + stats["duplicates"]
    assert drops == {} and echoes <= stats["resends"], stats


def strip_greedy(records):
    return [{k: r[k] for k in ("episode", "steps", "returns", "delivered")} for r in records]


@pytest.mark.multiprocess
def test_up_gives_the_same_snapshots_as_local_training(tmp_path):
    port = free_port()
    r = run_wolfpack(
        "up", "--spec", str(PAPER), "--episodes", "20", "--seed", "3", "--run", "dist",
        "--runs-dir", str(tmp_path), "--listen", f"tcp/127.0.0.1:{port}", "--no-progress",
        cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "distributed" in r.stdout and "ticks/s" in r.stdout
    # every child's log line came through with its prefix
    for name in ("router", "approximator", "world", "agent-0", "agent-1"):
        assert f"[{name}]" in r.stdout
    dist = RunDir(tmp_path / "dist")
    local = train_locally(tmp_path, "local", 20, 3)
    assert_same_snapshots(dist, local)
    assert strip_greedy(dist.read_episodes()) == strip_greedy(local.read_episodes())
    report = json.loads((dist.path / "report.json").read_text())
    assert report["mode"] == "distributed"
    assert report["bus"]["ticks"] == report["training"]["steps"] + 20
    # training speed is timed by the world's serving seconds, not the whole of `up`
    assert report["training"]["seconds"] == report["bus"]["seconds"] < report["wall_seconds"]
    assert_clean_world(report["bus"])


def foreign_agent(endpoint: str, run: str, agent_id: int, result: dict) -> None:
    """An agent written only from the README's contract: zenoh + msgpack, no wolfpack code."""
    root = f"wolfpack/{run}"
    rng = random.Random(7)
    with client_session(endpoint) as z:
        info = None
        while info is None:
            for reply in z.get(f"{root}/world/info", timeout=2.0):
                if reply.ok is not None:
                    info = msgpack.unpackb(reply.ok.payload.to_bytes())
        assert info["v"] == 1 and info["kind"] == "info"
        n_actions, episodes = info["action_space"]["n"], info["episodes"]
        result["info"] = info
        act = z.declare_publisher(
            f"{root}/agent/{agent_id}/act", congestion_control=zenoh.CongestionControl.BLOCK
        )
        last: dict[int, bytes] = {}
        ended, tenth = threading.Event(), threading.Event()

        def on_obs(sample):
            m = msgpack.unpackb(sample.payload.to_bytes())
            if m.get("v") != 3 or m.get("kind") != "obs":
                return
            if m["tick"] in last:  # the world sent it again: same answer
                act.put(last[m["tick"]])
                return
            # one action per lane; nil where the lane is idle or its episode ended here
            actions = [
                None if e is None or t or u else rng.randrange(n_actions)
                for e, t, u in zip(m["episode"], m["terminated"], m["truncated"], strict=True)
            ]
            reply = msgpack.packb({"v": 3, "kind": "act", "tick": m["tick"], "action": actions})
            last.clear()
            last[m["tick"]] = reply
            act.put(reply)

        def on_episode(sample):
            m = msgpack.unpackb(sample.payload.to_bytes())
            result.setdefault("episodes", []).append(m["episode"])
            if m["episode"] + 1 == 10:
                tenth.set()
            if m["final"]:
                ended.set()

        z.declare_subscriber(f"{root}/agent/{agent_id}/obs", on_obs)
        z.declare_subscriber(f"{root}/world/episode", on_episode)
        token = z.liveliness().declare_token(f"{root}/alive/agent/{agent_id}")
        assert tenth.wait(120)
        # agent 0 publishes a snapshot after 10 episodes, once it is on disk (its writer
        # thread may be a few ms behind the episode's end); ask for it while the run goes on
        deadline = time.monotonic() + 10
        while "snapshot" not in result and time.monotonic() < deadline:
            for reply in z.get(f"{root}/agent/0/snapshot", timeout=10.0):
                if reply.ok is not None:
                    result["snapshot"] = msgpack.unpackb(reply.ok.payload.to_bytes())
            time.sleep(0.01)
        assert ended.wait(120)
        token.undeclare()
        assert episodes == len(result["episodes"])


@pytest.mark.multiprocess
def test_a_foreign_client_joins_a_run_from_the_readme_contract(tmp_path, procs, router):
    procs.start("world", "world", "--spec", str(PAPER), "--episodes", "15", "--run", "mixed",
                "--runs-dir", str(tmp_path), "--connect", router)  # fmt: skip
    # agent 0 takes the world's spec (no --spec); agent 1 is the foreign client
    procs.start("agent-0", "agent", "--id", "0", "--run", "mixed", "--runs-dir", str(tmp_path),
                "--connect", router)  # fmt: skip
    result: dict = {}
    foreign_agent(router, "mixed", 1, result)
    assert procs.wait("world", 60) == 0, procs.log("world")
    assert procs.wait("agent-0", 60) == 0, procs.log("agent-0")
    run = RunDir(tmp_path / "mixed")
    assert len(run.read_episodes()) == 15 and result["episodes"] == list(range(15))
    assert result["info"]["observation_space"] == {"low": [1, 1, 0] * 2, "high": [8, 7, 2] * 2}
    world = json.loads((run.path / "world-0.stats.json").read_text())
    assert world["episodes"] == 15
    assert_clean_world(world)

    snap = result["snapshot"]
    assert (snap["v"], snap["kind"], snap["agent"], snap["episode"]) == (1, "snapshot", 0, 10)
    assert snap["snapshot_version"] == 1
    outer = msgpack.unpackb(snap["data"])
    assert outer["format"] == "wolfpack.wolf-phc" and outer["version"] == 1
    assert outer["crc32"] == zlib.crc32(outer["body"])
    body = msgpack.unpackb(outer["body"])
    q = np.frombuffer(body["q"], dtype="<f8").reshape(body["n_states"], body["n_actions"])
    assert q.shape[1] == 5 and q.shape[0] > 100 and np.isfinite(q).all()
    assert (run.agent_dir(0) / "snapshot-e000010.msgpack").read_bytes() == snap["data"]


@pytest.mark.multiprocess
def test_an_agent_with_another_spec_is_refused(tmp_path, procs, router):
    procs.start(
        "world", "world", "--spec", str(PAPER), "--episodes", "5", "--run", "strict",
        "--runs-dir", str(tmp_path), "--connect", router, "--join-timeout", "60",
    )  # fmt: skip
    r = run_wolfpack(
        "agent", "--id", "0", "--spec", str(PAPER), "--seed", "9", "--run", "strict",
        "--runs-dir", str(tmp_path), "--connect", router, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 1
    assert "differs from the world's" in r.stderr
    r = run_wolfpack("agent", "--id", "5", "--run", "strict", "--runs-dir", str(tmp_path),
                     "--connect", router, cwd=tmp_path)  # fmt: skip
    assert r.returncode == 1 and "not one of the run's [0, 1]" in r.stderr


# -- bad input on every key while a run trains ---------------------------------------------------
def fuzz_payloads(rng: random.Random, tick: int) -> dict[str, list[bytes]]:
    def pack(d):
        return msgpack.packb(d)

    garbage = [rng.randbytes(rng.randrange(0, 200)) for _ in range(4)]
    obs = {"v": 3, "kind": "obs", "tick": 0, "episode": [0], "step": [0],
           "observation": [[2, 1, 0, 7, 1, 0]], "reward": [0.0], "terminated": [False],
           "truncated": [False]}  # fmt: skip
    act = {"v": 3, "kind": "act", "tick": tick, "action": [1]}
    return {
        "obs": [
            *garbage,
            pack(obs),  # a stale tick
            pack({**obs, "v": 4, "tick": tick + 1}),  # a future schema version
            pack({**obs, "v": 1, "tick": tick + 1}),  # a retired one
            pack({**obs, "tick": tick, "observation": [[99, 1, 0, 7, 1, 0]]}),  # out of range
            # not what the world sent for a tick every agent has answered: the world is at
            # ``tick`` (its state came), so each agent answered ``tick - 1`` (lockstep).  A
            # well-formed obs of the tick an agent still expects is the world's own to it:
            # on an open bus nothing tells them apart (once, at the suite's load, a forged
            # one outran the world's); a secure run's access rules refuse its sender
            pack({**obs, "tick": max(tick - 1, 0)}),
            pack({**obs, "tick": 10**12}),  # far future
            pack({**obs, "tick": "soon"}),  # wrong type
            pack({**obs, "tick": tick + 1, "episode": [0, 1]}),  # lists of other lengths
            pack({"v": 3, "kind": "act", "tick": tick, "action": [1]}),  # wrong kind
            pack({**obs, "tick": tick + 1, "reward": [float("nan")]}),  # NaN
            pack({**obs, "tick": tick + 1, "reward": [float("inf")]}),  # infinity
            pack({**obs, "tick": -1}),  # negative
            rng.randbytes(300_000),  # oversized
        ],
        "act": [
            *garbage,
            pack({**act, "tick": 0}),  # stale
            pack({**act, "action": [77]}),  # out of range
            pack({**act, "action": [-1]}),  # out of range
            pack({**act, "action": [1, 2]}),  # more lanes than the run's
            pack({**act, "tick": 10**12}),  # future
            pack({**act, "v": 7}),  # wrong version
            pack({**act, "v": 1, "action": 1}),  # retired
            rng.randbytes(100_000),  # oversized
        ],
        "other": [*garbage, rng.randbytes(100_000), pack({"v": 1, "kind": "episode"}),
                  pack({"v": 1, "kind": "answer", "method": "kernel", "version": 1,
                        "states": [[1e308]], "actions": [], "latency_us": float("nan")})],
        "query": [
            *garbage[:2],
            pack({"v": 1, "kind": "rollback", "generation": 1, "episode": 10**12, "tick": 0}),
            pack({"v": 2, "kind": "rollback", "generation": 1, "episode": 0, "tick": 0}),
            pack({"v": 1, "kind": "act_query", "states": [[float("inf")] * 6],
                  "method": "kernel"}),
            pack({"v": 1, "kind": "fit", "methods": ["nope"], "options": {}}),
        ],
    }  # fmt: skip


def fuzz(endpoint: str, run: str, stop: threading.Event, counts: dict) -> None:
    root = f"wolfpack/{run}"
    rng = random.Random(1)
    latest = {"tick": 0}
    with client_session(endpoint) as z:

        def on_state(sample):
            with contextlib.suppress(Exception):
                latest["tick"] = msgpack.unpackb(sample.payload.to_bytes())["tick"]

        z.declare_subscriber(f"{root}/world/state", on_state)
        unexpected = z.liveliness().declare_token(f"{root}/alive/agent/9")
        while latest["tick"] < 200 and not stop.is_set():
            time.sleep(0.01)
        keys = {
            "obs": [f"{root}/agent/0/obs", f"{root}/agent/1/obs"],
            "act": [f"{root}/agent/0/act", f"{root}/agent/1/act", f"{root}/agent/9/act",
                    f"{root}/agent/x/act"],
            "other": [f"{root}/world/state", f"{root}/world/episode", f"{root}/world/info",
                      f"{root}/agent/0/snapshot", f"{root}/agent/1/snapshot",
                      f"{root}/approximator/act", f"{root}/approximator/answers",
                      f"{root}/approximator/fit", f"{root}/agent/0/control"],
        }  # fmt: skip
        queryables = [f"{root}/world/info", f"{root}/world/scene", f"{root}/world/history",
                      f"{root}/agent/0/snapshot",
                      f"{root}/agent/0/control", f"{root}/agent/1/control",
                      f"{root}/approximator/act", f"{root}/approximator/fit"]  # fmt: skip
        while not stop.is_set():
            payloads = fuzz_payloads(rng, latest["tick"])
            for kind, key_list in keys.items():
                for key in key_list:
                    for p in payloads[kind]:
                        z.put(key, p)
                        counts["sent"] = counts.get("sent", 0) + 1
            # queries with garbage and ill-formed requests on every queryable
            for key in queryables:
                for p in payloads["query"]:
                    replies = list(z.get(key, payload=p, timeout=1.0))
                    counts["queries"] = counts.get("queries", 0) + 1
                    counts["replies"] = counts.get("replies", 0) + len(replies)
        unexpected.undeclare()


@pytest.mark.multiprocess
def test_bad_input_on_every_key_is_dropped_counted_and_changes_nothing(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    up = subprocess.Popen(
        wolfpack_argv("up", "--spec", str(PAPER), "--episodes", "40", "--seed", "5", "--run",
                      "fuzzed", "--runs-dir", str(tmp_path), "--listen", endpoint,
                      "--no-progress"),
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONPATH": str(PAPER.parents[2])},
    )  # fmt: skip
    wait_for_port(port)
    stop, counts = threading.Event(), {}
    fuzzer = threading.Thread(target=fuzz, args=(endpoint, "fuzzed", stop, counts))
    fuzzer.start()
    try:
        out, _ = up.communicate(timeout=240)
    finally:
        stop.set()
        fuzzer.join(30)
        if up.poll() is None:
            up.kill()
    assert up.returncode == 0, out
    print(f"\nfuzzer: {counts}")
    assert counts.get("sent", 0) + counts.get("queries", 0) >= 10_000, counts
    fuzzed = RunDir(tmp_path / "fuzzed")
    assert not (fuzzed.path / "restarts.json").exists()  # no process died
    assert_same_snapshots(fuzzed, train_locally(tmp_path, "clean", 40, 5))
    world = json.loads((fuzzed.path / "world-0.stats.json").read_text())["drops"]
    for reason in ("malformed", "stale-tick", "future-tick", "range", "version", "oversized",
                   "unknown-agent"):  # fmt: skip
        assert world.get(f"act/{reason}", 0) > 0, world
    for i in range(2):
        agent = json.loads((fuzzed.path / f"agent-{i}.stats.json").read_text())["drops"]
        for reason in ("malformed", "stale-tick", "unexpected-tick", "range", "version",
                       "oversized", "field", "kind"):  # fmt: skip
            # "conflict" needs a bad observation to land between an agent's answer and the
            # world's next tick, which a live run only sometimes allows: see the next test
            assert agent.get(f"obs/{reason}", 0) > 0, agent
        for reason in ("malformed", "version"):
            assert agent.get(f"rollback/{reason}", 0) > 0, agent
    assert "dropped act" in out and "dropped obs" in out


# -- failures and shutdown -------------------------------------------------------------------
def start_up(tmp_path, run, episodes=400, restarts=3):
    port = free_port()
    spec = tmp_path / "spec.toml"
    text = PAPER.read_text().split("[supervision]")[0]
    spec.write_text(text + f"[supervision]\nrestarts = {restarts}\n")
    p = subprocess.Popen(
        wolfpack_argv("up", "--spec", str(spec), "--episodes", str(episodes), "--run", run,
                      "--runs-dir", str(tmp_path), "--listen", f"tcp/127.0.0.1:{port}",
                      "--no-progress"),
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(PAPER.parents[2])}, preexec_fn=sigint_default,
    )  # fmt: skip
    lines = []
    for line in p.stdout:
        lines.append(line)
        if "agents are alive; starting" in line:
            break
    else:
        raise AssertionError("run did not start:\n" + "".join(lines))
    return p, psutil.Process(p.pid).children()


@pytest.mark.multiprocess
def test_a_failing_child_is_named_and_everything_stops(tmp_path):
    """Without restarts in the spec a crash ends the run (test_faults.py: with them)."""
    up, children = start_up(tmp_path, "crash", restarts=0)

    def agent_id(c):
        cmd = c.cmdline()
        return cmd[cmd.index("--id") + 1] if "--id" in cmd else None

    victim = next(c for c in children if agent_id(c) == "1")
    victim.send_signal(signal.SIGKILL)
    _, err = up.communicate(timeout=60)
    assert up.returncode == 1
    assert "agent-1 exited with code -9" in err
    _, alive = psutil.wait_procs(children, timeout=15)
    assert not alive


@pytest.mark.multiprocess
def test_ctrl_c_stops_every_process_cleanly(tmp_path):
    up, children = start_up(tmp_path, "interrupted")
    assert len(children) == 5  # router, approximator, world, two agents
    time.sleep(0.5)
    up.send_signal(signal.SIGINT)
    up.communicate(timeout=60)
    assert up.returncode == 130
    _, alive = psutil.wait_procs(children, timeout=15)
    assert not alive


def test_an_agent_drops_a_conflicting_observation_and_answers_a_resend_again():
    """An agent that has answered tick t drops a different observation for tick t
    ("conflict") and answers the world's resend of the same bytes with the same reply; the
    obs handler runs on a real Zenoh session whose act publisher we watch."""
    from agents.process import AgentProcess
    from bus.keys import Keys
    from bus.ticks import Act, Obs
    from deploy.local import make_robot
    from deploy.spec import load_spec

    spec = load_spec(PAPER)
    env = spec.world.build(0)
    robot = make_robot(spec, 0, env.n_actions, env.observation_space)
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{free_port()}"]))
    keys = Keys("conflict")
    replies: list[bytes] = []
    with zenoh.open(conf) as session:
        session.declare_subscriber(keys.act(0), lambda s: replies.append(s.payload.to_bytes()))
        proc = AgentProcess(session, keys, robot, episodes=1, snapshot_every=1,
                            save_snapshot=lambda *a: None)  # fmt: skip
        proc._act_pub = session.declare_publisher(keys.act(0))
        env.reset(episode=0)
        seen = tuple(int(v) for v in env.observations()[0])
        obs = Obs(0, (0,), (0,), (seen,), (0.0,), (False,), (False,)).encode()
        other = Obs(0, (0,), (0,), (seen,), (-1.0,), (False,), (False,)).encode()
        proc._handle(obs)
        proc._handle(other)  # a different observation for the tick it answered
        proc._handle(obs)  # the world's resend
        deadline = time.monotonic() + 5
        while len(replies) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
    drops = proc.stats()["drops"]
    assert drops == {"obs/conflict": 1}, drops
    assert proc.duplicates == 1
    assert len(replies) == 2 and replies[0] == replies[1]
    assert Act.decode(replies[0]).tick == 0
