"""The evaluation phase over the bus: after training, the world plays every bottom-row start
with the agent processes acting greedily (eq. 26) and asking approximator/act for the states
their tables never visited.  Its figures and choices equal the in-process evaluation of the
same run; bad input on the evaluation's messages is dropped and counted; with the
approximator killed mid-evaluation the agents use their own tables, count it, and the run
finishes."""

from __future__ import annotations

import contextlib
import json
import signal
import threading
import time
from pathlib import Path

import msgpack
import psutil
import pytest
import zenoh
from test_faults import Up, kill_after_the_last_episode

from bus.net import free_port, wait_for_port
from deploy.evaluation import run_evaluation
from deploy.spec import load_spec
from storage.rundir import RunDir

from conftest import PAPER

TRACE = PAPER.with_name("grid-paper-trace.toml")

pytestmark = pytest.mark.multiprocess

METHODS = ["qtable", "kernel", "mlp"]


def spec_with_timeout(tmp_path: Path, timeout: float) -> Path:
    text = TRACE.read_text()
    assert "timeout = 0.1 " in text
    p = tmp_path / "spec.toml"
    p.write_text(text.replace("timeout = 0.1 ", f"timeout = {timeout} ", 1))
    return p


def client(endpoint: str, timeout: float = 30.0) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


class FirstEvalObs:
    """Set when agent 0 gets its first evaluation tick (an obs with a method); keeps that
    message's body."""

    def __init__(self, z: zenoh.Session, root: str) -> None:
        self.seen = threading.Event()
        self.body: dict | None = None
        self.sub = z.declare_subscriber(f"{root}/agent/0/obs", self._on)

    def _on(self, sample) -> None:
        try:
            body = msgpack.unpackb(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(body, dict) and body.get("method") and self.body is None:
            self.body = body
            self.seen.set()


def in_process(run_dir: RunDir, policy: str = "greedy", methods=METHODS) -> dict:
    spec = load_spec(run_dir.path / "spec.toml")
    return run_evaluation(
        spec, run_dir, methods=methods, starts="bottom-row", client=None, png=False,
        log=lambda *_: None, policy=policy,
    )  # fmt: skip


def test_up_evaluates_with_the_agent_processes_as_in_process_and_drops_bad_input(tmp_path):
    """`wolfpack up --evaluate bottom-row`: the world drives the agent processes through
    the three passes; the figures and every start's outcome equal the in-process evaluation
    of the same run (the service's saved models, the final snapshots).  A generous timeout
    (5 s) so a loaded machine does not turn answers into fallbacks: that path is the next
    test's."""
    run, root = "evalbus", "wolfpack/evalbus"
    spec = spec_with_timeout(tmp_path, 5.0)
    up = Up(tmp_path, run, "--spec", str(spec), "--episodes", "30", "--seed", "3",
            "--evaluate", "bottom-row")  # fmt: skip
    with client(f"tcp/127.0.0.1:{up.port}") as z:
        first = FirstEvalObs(z, root)
        assert first.seen.wait(150), up.text()
        # bad input on the evaluation's keys, while it runs
        obs, act = f"{root}/agent/0/obs", f"{root}/agent/0/act"
        lanes = len(first.body["episode"])
        z.put(obs, b"\xc1garbage")
        z.put(obs, msgpack.packb({**first.body, "v": 2}))
        z.put(obs, msgpack.packb({**first.body, "kind": "eval_obs", "v": 1}))  # retired
        z.put(obs, msgpack.packb({**first.body, "tick": 0}))
        z.put(obs, msgpack.packb({**first.body, "episode": [0] * (lanes + 1)}))
        training = {k: v for k, v in first.body.items() if k != "method"}
        z.put(obs, msgpack.packb({**training, "tick": first.body["tick"] + 1}))  # not training
        bad_act = {"v": 3, "kind": "act", "tick": first.body["tick"], "action": [99] * lanes,
                   "saved": 0}  # fmt: skip
        z.put(act, msgpack.packb(bad_act))
        z.put(act, msgpack.packb({**bad_act, "tick": 0, "action": [None] * lanes}))
        z.put(act, msgpack.packb({"v": 1, "kind": "eval_act", "tick": 0, "action": [None]}))
        z.put(f"{root}/world/evaluation", b"\x92\x01")
        replies = list(z.get(f"{root}/agent/0/control",
                             payload=msgpack.packb({"v": 2, "kind": "evaluate", "tick": -1}),
                             timeout=5.0))  # fmt: skip
        assert replies and replies[0].err is not None
        assert up.finish(180) == 0, up.text()
    out = up.text()
    assert "steps answered by the approximator" in out and "agent processes" in out

    rd = RunDir(tmp_path / run)
    dist = json.loads((rd.path / "eval-bottom-row.json").read_text())
    assert dist["robots"] == "agent processes" and dist["error"] is None
    assert [f["method"] for f in dist["fits"]] == ["kernel", "mlp"]
    local = in_process(rd)
    assert [m["method"] for m in dist["methods"]] == METHODS
    for got, want in zip(dist["methods"], local["methods"], strict=True):
        assert got == want, (got["method"], got, want)
    by = {m["method"]: m for m in dist["methods"]}
    assert len(by["kernel"]["steps_by_start"]) == 56
    assert by["kernel"]["approximator_share"] > 0 and by["qtable"]["approximator_share"] == 0

    agents = [json.loads((rd.path / f"agent-{i}.stats.json").read_text()) for i in (0, 1)]
    world = json.loads((rd.path / "world-0.stats.json").read_text())
    for a in agents:
        ev = a["evaluation"]
        assert ev["fallbacks"] == {} and ev["answered"] > 0 and ev["ticks"] > 0
    assert world["evaluation"]["methods"] == METHODS and world["evaluation"]["error"] is None
    svc = json.loads((rd.path / "approximator-0.stats.json").read_text())
    # both agents ask for the same unknown states: each is computed once per model version
    assert svc["cache"]["hits"] >= svc["cache"]["misses"] > 0, svc["cache"]
    d0 = agents[0]["drops"]
    assert d0["obs/malformed"] == 1 and d0["obs/version"] == 2, d0
    assert d0["obs/stale-tick"] == 1 and d0["obs/field"] == 1 and d0["obs/phase"] == 1, d0
    assert d0["control/field"] == 1 and d0["evaluation/malformed"] == 1, d0
    assert agents[1]["drops"]["evaluation/malformed"] == 1
    wd = world["drops"]
    assert wd["act/range"] == 1 and wd["act/version"] == 1, wd
    # the stale act sent, and the answers to the world's own resends (a loaded machine's:
    # 9 of them beside other tests at load 20), at most one per resend
    echoes = wd["act/stale-tick"] - 1 + world["duplicates"]
    assert 0 <= echoes <= world["resends"], world
    print(
        f"\nevaluation over the bus: {world['evaluation']['ticks']} ticks in "
        f"{world['evaluation']['seconds']} s; "
        + ", ".join(f"{m['method']} {m['delivered']}/{m['starts']}" for m in dist["methods"])
    )


def test_approximator_killed_during_the_evaluation_agents_use_their_tables(tmp_path, procs):
    """The service is killed (SIGKILL) as the evaluation's first tick goes out, after the
    fits: every ask of the kernel and MLP passes fails, each agent counts it and answers
    from its own table, so those passes play exactly as the table alone; the run ends."""
    run, root = "evalfault", "wolfpack/evalfault"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs.start("router", "router", "--listen", endpoint)
    wait_for_port(port)
    common = ["--run", run, "--runs-dir", str(tmp_path), "--connect", endpoint]
    spec = ["--spec", str(TRACE), "--episodes", "30", "--seed", "3"]
    service = procs.start("approximator", "approximator", *common)
    with client(endpoint) as z:
        first = FirstEvalObs(z, root)
        procs.start("world", "world", *spec, *common, "--evaluate", "bottom-row")
        for i in (0, 1):
            procs.start(f"agent-{i}", "agent", "--id", str(i), *spec, *common)
        assert first.seen.wait(150), procs.log("world")
        service.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        for name in ("world", "agent-0", "agent-1"):
            assert procs.wait(name, 150) == 0, procs.log(name)
        finished = time.monotonic() - killed
    rd = RunDir(tmp_path / run)
    dist = json.loads((rd.path / "eval-bottom-row.json").read_text())
    assert [f["method"] for f in dist["fits"]] == ["kernel", "mlp"]  # fitted before the kill
    by = {m["method"]: m for m in dist["methods"]}
    agents = [json.loads((rd.path / f"agent-{i}.stats.json").read_text()) for i in (0, 1)]
    fallbacks = sum(sum(a["evaluation"]["fallbacks"].values()) for a in agents)
    failed = sum(sum(by[m]["fallback_failures"].values()) for m in ("kernel", "mlp"))
    assert failed > 0 and fallbacks == failed
    assert set(by["kernel"]["fallback_failures"]) <= {"timeout"}
    # what the same run's evaluation gives with the service (the models it saved)
    served = {m["method"]: m for m in in_process(rd)["methods"]}
    assert served["kernel"]["approximator_share"] > 0
    assert served["kernel"]["steps_by_start"] != by["qtable"]["steps_by_start"]
    for m in ("kernel", "mlp"):
        assert by[m]["approximator_share"] == 0.0
        assert by[m]["steps_by_start"] == by["qtable"]["steps_by_start"]
        assert by[m]["delivered_by_start"] == by["qtable"]["delivered_by_start"]
    print(
        f"\napproximator killed at the evaluation's first tick: {fallbacks} lane-steps fell "
        f"back to the tables; the run finished {finished:.2f} s later"
    )


def test_an_agent_killed_after_training_ends_the_evaluation_with_a_clear_error(tmp_path):
    """Killed after training's last episode, while the world fits the models: it is not
    restarted (a new process cannot take over its lanes), the world ends the evaluation at
    once with an error naming it, the other agent leaves, and up says so and exits 1."""
    run = "evalkill"
    up = Up(tmp_path, run, "--spec", str(TRACE), "--episodes", "15", "--seed", "3",
            "--evaluate", "bottom-row")  # fmt: skip
    kill_after_the_last_episode(up, 0)
    killed = time.monotonic()
    assert up.finish(120) == 1, up.text()
    took = time.monotonic() - killed
    out = up.text()
    assert "[agent-0] exited with code -9 after the run's last episode; not restarted" in out
    assert "EVALUATION FAILED: it stopped early: agents [0] left during the evaluation" in out
    assert "wolfpack up: the evaluation failed" in out
    ev = json.loads((tmp_path / run / "eval-bottom-row.json").read_text())
    assert ev["error"] == "agents [0] left during the evaluation", ev["error"]
    assert took < 60, f"the evaluation took {took:.0f} s to end after the kill"
    report = (tmp_path / run / "report.md").read_text().splitlines()
    assert report[2].startswith("**The evaluation `eval-bottom-row.json` failed"), report[:4]


def test_resume_of_a_run_stopped_during_its_evaluation_evaluates_without_retraining(tmp_path):
    """up --evaluate stopped (Ctrl-C) in the middle of its evaluation; up --resume (no
    --evaluate: the run remembers it) starts from the checkpoint of training's end (a
    10-episode run with snapshots every 10 and every 25 alike), retrains nothing, plays the
    evaluation, and its figures equal the in-process evaluation of the same run."""
    run, root = "evalresume", "wolfpack/evalresume"
    spec = spec_with_timeout(tmp_path, 5.0)
    up = Up(tmp_path, run, "--spec", str(spec), "--episodes", "10", "--seed", "3",
            "--evaluate", "bottom-row")  # fmt: skip
    with client(f"tcp/127.0.0.1:{up.port}") as z:
        first = FirstEvalObs(z, root)
        assert first.seen.wait(150), up.text()
        # hold the evaluation where it is (the answer cache made it fast enough to end before
        # a Ctrl-C landed, seen on a fresh clone): the agents stopped, the world waits for them
        agents = [up.child("agent-0"), up.child("agent-1")]
        world = up.child("world")
        for a in agents:
            a.suspend()
        up.proc.send_signal(signal.SIGINT)
        world.wait(60)  # stopped by up mid-evaluation, before any agent could answer again
        for a in agents:
            with contextlib.suppress(psutil.NoSuchProcess):
                a.resume()  # its SIGTERM from up is then handled
        up.finish(60)
    rd = RunDir(tmp_path / run)
    assert not (rd.path / "eval-bottom-row.json").exists()
    assert rd.read_checkpoints() and max(rd.read_checkpoints()) == 10
    episodes = (rd.path / "episodes.jsonl").read_bytes()
    snapshots = {p.name: p.read_bytes() for p in rd.agent_dir(0).glob("*.msgpack")}

    resumed = Up(tmp_path, None, "--resume", str(rd.path))
    assert resumed.finish(180) == 0, resumed.text()
    out = resumed.text()
    assert "steps answered by the approximator" in out, out
    assert (rd.path / "episodes.jsonl").read_bytes() == episodes  # nothing retrained
    assert {p.name: p.read_bytes() for p in rd.agent_dir(0).glob("*.msgpack")} == snapshots
    world = json.loads((rd.path / "world-0.stats.json").read_text())
    assert world["ticks"] == 0 and world["evaluation"]["error"] is None, world
    dist = json.loads((rd.path / "eval-bottom-row.json").read_text())
    assert [f["method"] for f in dist["fits"]] == ["kernel", "mlp"]
    for got, want in zip(dist["methods"], in_process(rd)["methods"], strict=True):
        assert got == want, got["method"]


def test_the_evaluate_message_carries_the_policy_and_its_seed():
    """Version 2 of ``evaluate``: policy, epsilon and seed (an agent of version 1 would have
    played greedily whatever it was asked, so version 1 is refused saying what changed)."""
    from agents.choice import CHOICES
    from bus.codec import MessageError
    from bus.control import EVAL_POLICIES, Evaluate, query_kind

    assert EVAL_POLICIES == CHOICES
    msg = Evaluate(generation=1, tick=40, starts="bottom-row", n_starts=56, lanes=56,
                   methods=("qtable",), ask="unvisited", escape=False, timeout=0.1,
                   policy="epsilon-greedy", epsilon=0.05, seed=2**62)  # fmt: skip
    assert Evaluate.decode(msg.encode()) == msg
    body = msgpack.unpackb(msg.encode())
    assert body["v"] == 2
    for changes, reason, words in (
        ({"v": 1}, "version", "since version 2 `policy`"),
        ({"policy": "boltzmann"}, "range", "policy 'boltzmann'"),
        ({"epsilon": 1.5}, "range", "epsilon = 1.5"),
        ({"seed": -1}, "range", "seed = -1"),
    ):
        with pytest.raises(MessageError) as err:
            Evaluate.decode(msgpack.packb({**body, **changes}))
        assert err.value.reason == reason and words in str(err.value), err.value
    del body["policy"]
    with pytest.raises(MessageError):
        Evaluate.decode(msgpack.packb(body))
    # the agent dispatches its control queries by kind, whatever their version
    assert query_kind(msgpack.packb({**body, "v": 1})) == "evaluate"
    assert query_kind(b"\xc1") is None and query_kind(msgpack.packb([1])) is None


@pytest.mark.timeout(600)  # a run, its evaluation over the bus and two in process
def test_up_evaluates_a_sampled_policy_as_eval_does_in_process(tmp_path):
    """`wolfpack up --evaluate bottom-row --policy sample`: the world's evaluate carries the
    policy and the run seed, the agent processes sample their pi from the evaluation's own
    generators, and every start's outcome equals `wolfpack eval --policy sample` in process
    on the same run (the service's saved models, the final snapshots); greedy differs."""
    run = "evalsample"
    spec = spec_with_timeout(tmp_path, 5.0)
    up = Up(tmp_path, run, "--spec", str(spec), "--episodes", "30", "--seed", "3",
            "--evaluate", "bottom-row", "--policy", "sample")  # fmt: skip
    assert up.finish(240) == 0, up.text()
    assert "(sample Q-tables" in up.text()
    rd = RunDir(tmp_path / run)
    assert json.loads((rd.path / "up.json").read_text())["policy"] == "sample"
    assert not (rd.path / "eval-bottom-row.json").exists()
    dist = json.loads((rd.path / "eval-bottom-row-sample.json").read_text())
    assert dist["robots"] == "agent processes" and dist["error"] is None
    assert dist["policy"] == "sample"
    local = in_process(rd, "sample")
    assert local["policy"] == "sample"
    assert [m["method"] for m in dist["methods"]] == METHODS
    for got, want in zip(dist["methods"], local["methods"], strict=True):
        assert got["delivered_by_start"] == want["delivered_by_start"], got["method"]
        assert got["steps_by_start"] == want["steps_by_start"], got["method"]
        assert got == want, (got["method"], got, want)
    (greedy,) = in_process(rd, "greedy", ["qtable"])["methods"]  # the policy reached them
    assert dist["methods"][0]["steps_by_start"] != greedy["steps_by_start"]
    agents = [json.loads((rd.path / f"agent-{i}.stats.json").read_text()) for i in (0, 1)]
    assert all(a["evaluation"]["fallbacks"] == {} for a in agents)
    print("\nsampled evaluation over the bus: " + ", ".join(
        f"{m['method']} {m['delivered']}/{m['starts']}" for m in dist["methods"]))  # fmt: skip
