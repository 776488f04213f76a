"""The approximator service between real processes: a run trains over Zenoh while the service
caches the agents' snapshots; after the agents have left, a plain zenoh-python + msgpack
client (the README's contract only) fits models and asks for actions; bad requests get error
replies and are counted; models come back after a restart."""

from __future__ import annotations

import json
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from approximator.client import ApproximatorClient, BusFallback
from approximator.data import from_snapshots
from approximator.models import build_model
from approximator.store import ModelStore
from bus.keys import Keys
from bus.net import wait_for_port
from deploy.evaluation import ModelFallback, evaluate
from deploy.spec import load_spec
from storage.rundir import RunDir
from world.grid import GridTransport, bottom_row_starts

from conftest import PAPER

pytestmark = pytest.mark.multiprocess


def client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def ask(z, key: str, body, timeout: float = 60.0):
    """One query; (True, decoded reply) or (False, decoded error reply)."""
    payload = body if isinstance(body, bytes) else msgpack.packb(body)
    for reply in z.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return True, msgpack.unpackb(reply.ok.payload.to_bytes())
        return False, msgpack.unpackb(reply.err.payload.to_bytes())
    return None, None


def wait_alive(z, key: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list(z.liveliness().get(key, timeout=1.0)):
            return
        time.sleep(0.2)
    raise AssertionError(f"{key} never came up")


def test_service_fits_after_the_agents_left_and_answers_a_foreign_client(tmp_path, procs, router):
    run, root = "svc", "wolfpack/svc"
    common = ["--run", run, "--runs-dir", str(tmp_path), "--connect", router]
    procs.start("approximator", "approximator", *common)
    with client(router) as z:
        wait_alive(z, f"{root}/alive/approximator/0")
        # before any run: a fit is refused, and says why
        first = {"v": 1, "kind": "fit", "methods": ["kernel"], "options": {}}
        ok, err = ask(z, f"{root}/approximator/fit", first)
        assert (
            ok is False and err["kind"] == "error" and err["reason"] in ("no-world", "no-snapshots")
        )

        spec = ["--spec", str(PAPER), "--episodes", "15", "--seed", "2"]
        procs.start("world", "world", *spec, *common)
        for i in (0, 1):
            procs.start(f"agent-{i}", "agent", "--id", str(i), *spec, *common)
        for name in ("world", "agent-0", "agent-1"):
            assert procs.wait(name, 120) == 0, procs.log(name)
        # the agents are gone: the service fits on the snapshots it cached while they ran
        assert not list(z.get(f"{root}/agent/*/snapshot", timeout=1.0))
        answers = []
        z.declare_subscriber(
            f"{root}/approximator/answers",
            lambda s: answers.append(msgpack.unpackb(s.payload.to_bytes())),
        )
        fit = {
            "v": 1,
            "kind": "fit",
            "methods": ["kernel", "mlp"],
            "options": {"kernel": {"mode": "vote", "bandwidth": 0.5}, "mlp": {"epochs": 20}},
        }
        ok, res = ask(z, f"{root}/approximator/fit", fit, timeout=120)
        assert ok, res
        assert res["kind"] == "fitted" and res["snapshots"] == {"0": 15, "1": 15}
        by = {m["method"]: m for m in res["models"]}
        assert by["kernel"]["version"] == 1 and by["mlp"]["version"] == 1
        assert by["kernel"]["accuracy"] == 1.0 and by["kernel"]["samples"] > 100

        states = [[2, 1, 0, 7, 1, 0], [8, 1, 0, 1, 1, 0], [3, 4, 1, 5, 4, 2]]
        good = {"v": 1, "kind": "act_query", "states": states, "method": "kernel"}
        ok, act = ask(z, f"{root}/approximator/act", good)
        assert ok, act
        assert act["kind"] == "act_result" and act["version"] == 1 and act["agents"] == [0, 1]
        assert len(act["actions"]) == 3 and all(0 <= a < 5 for row in act["actions"] for a in row)
        assert act["distance"][0] == 0.0  # the start state was visited
        # the same model fitted in this process on the run's files answers the same
        rd = RunDir(tmp_path / run)
        env = load_spec(PAPER).world.build(0)
        data = from_snapshots({i: rd.read_snapshot(i) for i in (0, 1)}, env.observation_space)
        local = build_model("kernel", {"mode": "vote", "bandwidth": 0.5})
        local.fit(data, env.observation_space)
        assert local.act(np.array(states))[0].tolist() == act["actions"]

        # an agent asking for itself gets its own column alone (from the cached answers)
        act_key = f"{root}/approximator/act"
        for agent in (0, 1):
            ok, mine = ask(z, act_key, {**good, "agent": agent})
            assert ok and mine["agents"] == [agent] and mine["version"] == 1, mine
            assert mine["actions"] == [[row[agent]] for row in act["actions"]]
            assert mine["distance"] == act["distance"]
        # a foreign client's query without the field is still answered in full, as before
        ok, again = ask(z, act_key, good)
        assert ok and again == act
        # bad values of the field are refused, saying why
        for bad, reason in ((7, "unknown-agent"), (-1, "range"), ("0", "field"), (True, "field")):
            ok, err = ask(z, act_key, {**good, "agent": bad})
            assert ok is False and err["reason"] == reason and "agent" in err["message"], err

        # bad requests: an error reply each, with the reason, and the service keeps serving
        cases = {
            "malformed": b"\xc1garbage",
            "version": {**good, "v": 2},
            "kind": {**good, "kind": "fit"},
            "width": {**good, "states": [[2, 1, 0, 7, 1]]},
            "range": {**good, "states": [[9, 1, 0, 7, 1, 0]]},
            "field": {**good, "states": [[2.0, 1, 0, float("nan"), 1, 0]]},
            "oversized": {**good, "states": [[2, 1, 0, 7, 1, 0]] * 1025},
        }
        for reason, body in cases.items():
            ok, err = ask(z, act_key, body)
            assert ok is False and err["reason"] == reason, (reason, err)
            assert err["message"]
        ok, err = ask(z, act_key, {**good, "method": "svm"})
        assert ok is False and err["reason"] == "range" and "svm" in err["message"]
        ok, err = ask(z, f"{root}/approximator/fit", {**fit, "options": {"mlp": {"epochs": -1}}})
        assert ok is False and err["reason"] == "options"
        ok, _ = ask(z, act_key, good)
        assert ok
        deadline = time.monotonic() + 5
        while len(answers) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert answers and answers[0]["kind"] == "answer" and answers[0]["states"] == states
        assert answers[0]["actions"] == act["actions"] and answers[0]["latency_us"] > 0

        # act queries are answered while a fit runs, by the previous model: an act sent after
        # the fit had started (its reply's seconds tell when it did) gets version 1
        during, fit_sent, fit_done = [], threading.Event(), []

        def refit():
            slow = {**fit, "methods": ["mlp"], "options": {"mlp": {"epochs": 150, "patience": 150}}}
            fit_sent.set()
            during.append(ask(z, f"{root}/approximator/fit", slow, timeout=120))
            fit_done.append(time.monotonic())

        t = threading.Thread(target=refit)
        t.start()
        assert fit_sent.wait(10)
        acts = []  # (sent at, version)
        while not fit_done:
            sent_at = time.monotonic()
            ok, mid = ask(z, act_key, {**good, "method": "mlp"})
            assert ok, mid
            acts.append((sent_at, mid["version"]))
        t.join(150)
        assert during[0][0] and during[0][1]["models"][0]["version"] == 2
        started = fit_done[0] - during[0][1]["models"][0]["seconds"]  # at the latest
        overlapped = [v for sent, v in acts if sent > started]
        assert overlapped and overlapped[0] == 1, (acts, started)
        versions = [v for _, v in acts]
        assert versions == sorted(versions) and set(versions) <= {1, 2}
        ok, after = ask(z, act_key, {**good, "method": "mlp"})
        assert ok and after["version"] == 2
    # restart: the models come back from runs/<run>/approximator/
    procs.stop_all()
    stats = json.loads((tmp_path / run / "approximator-0.stats.json").read_text())
    assert stats["fits"] == 3 and stats["act_queries"] >= 3
    assert stats["cache"]["hits"] > 0 and stats["cache"]["misses"] > 0
    assert stats["drops"]["act/unknown-agent"] == 1
    assert stats["drops"]["act/width"] == 1 and stats["drops"]["act/oversized"] == 1
    assert stats["drops"]["fit/options"] == 1
    procs.procs.clear()
    procs.start("router2", "router", "--listen", router)
    wait_for_port(int(router.rsplit(":", 1)[1]))
    procs.start("approximator2", "approximator", *common)
    with client(router) as z:
        wait_alive(z, f"{root}/alive/approximator/0")
        ok, again = ask(z, f"{root}/approximator/act", good)
        assert ok and again["actions"] == act["actions"] and again["version"] == 1
        # 300 states answered by kernel version 1 (and cached), asked again after a refit
        rng = np.random.default_rng(5)
        wide = np.column_stack([rng.integers(lo, hi + 1, 300) for lo, hi in
                                zip(env.observation_space.low, env.observation_space.high,
                                    strict=True)]).tolist()  # fmt: skip
        wide_q = {**good, "states": wide}
        ok, wide1 = ask(z, f"{root}/approximator/act", wide_q)
        assert ok and wide1["version"] == 1
        refit = {**fit, "methods": ["kernel"], "options": {"kernel": {"bandwidth": 2.0}}}
        ok, res = ask(z, f"{root}/approximator/fit", refit, timeout=60)
        assert ok and res["models"][0]["version"] == 2
        # the new version's answers, computed by it: nothing of version 1 comes from the cache
        ok, wide2 = ask(z, f"{root}/approximator/act", wide_q)
        v2 = ModelStore(rd.path / "approximator").load_models()["kernel"][0]
        assert ok and wide2["version"] == 2
        assert wide2["actions"] == v2.act(np.array(wide))[0].tolist()
        assert wide2["actions"] != wide1["actions"]  # the refit changed some answers

        # robots asking the service over the bus act exactly as with the saved model here
        keys = Keys(run)
        api = ApproximatorClient(z, keys)
        starts = bottom_row_starts(env.layout, 2)[::7]
        snaps = {i: rd.read_snapshot(i) for i in (0, 1)}
        model, record = ModelStore(rd.path / "approximator").load_models()["kernel"]
        assert record["version"] == 2
        cache: dict = {}
        local = evaluate(env, snaps, "kernel", starts,
                         fallback_factory=lambda a, c: ModelFallback(model, c, cache))  # fmt: skip

        def over_bus(a, c, t=2.0):
            return BusFallback(api, a, "kernel", timeout=t)

        remote = evaluate(env, snaps, "kernel", starts, fallback_factory=over_bus)
        assert remote.to_dict() == local.to_dict() and remote.answered > 0
        assert remote.failures == {}

    # with the service gone, robots time out, count it and use their own tables
    procs.stop_all()
    procs.procs.clear()
    procs.start("router3", "router", "--listen", router)
    wait_for_port(int(router.rsplit(":", 1)[1]))
    with client(router) as z:
        api = ApproximatorClient(z, Keys(run))  # over_bus uses it
        short = GridTransport(env.layout, 2, max_steps=8)
        alone = evaluate(short, snaps, "qtable", starts[:2])
        lost = evaluate(short, snaps, "kernel", starts[:2],
                        fallback_factory=lambda a, c: over_bus(a, c, 0.05))  # fmt: skip
        assert lost.failures["timeout"] > 0 and lost.answered == 0
        assert [p for p in lost.paths] == [p for p in alone.paths]


def test_a_service_that_holds_a_query_past_the_timeout_counts_as_a_timeout(router):
    """Zenoh ends a query its queryable holds past the timeout with an error reply of its
    own ("Timeout"), not the service's ErrorReply: the client reports it as a timeout, as it
    does when no reply comes at all (an evaluation counts fallbacks by that reason)."""
    keys = Keys("held")
    held = []  # the queries a stuck service took and never answered
    with client(router) as zs, client(router) as zc:
        zs.declare_queryable(keys.approximator_act, held.append)
        fallback = BusFallback(ApproximatorClient(zc, keys), 0, "kernel", timeout=0.3)
        deadline = time.monotonic() + 20
        while not held and time.monotonic() < deadline:  # until the route is known
            assert fallback([0, 0, 1, 1, 0, 0, 0]) is None
        assert held, "the query never reached the held queryable"
        assert fallback([0, 0, 1, 1, 0, 0, 0]) is None
        assert set(fallback.failures) == {"timeout"}, fallback.failures
        assert fallback.answered == 0
