"""Mutual TLS and access control with real sessions: a secure run under attack from clients
holding real certificates of the run, and clients that hold none or the wrong CA's."""

from __future__ import annotations

import contextlib
import json
import os
import stat
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from bus.net import free_port, wait_for_port
from bus.run import WorldState
from bus.session import make_config
from bus.ticks import Act
from deploy.certs import access_rules, identity_names, make_certs
from storage.rundir import RunDir

from conftest import PAPER, run_wolfpack, wolfpack_argv
from test_distributed import (
    assert_clean_world,
    assert_same_snapshots,
    strip_greedy,
    train_locally,
)

RUN = "secure"
MARKED = 10**8  # forged acts for tick MARKED + t: a world that got one drops it as future-tick


def open_as(config, endpoint, mode=None, listen=()):
    return zenoh.open(make_config(config, mode=mode, connect=[endpoint], listen=listen))


class Rogues:
    """Sessions with real certificates of the run that try what their identity may not: agent
    1 acts for agent 0 and listens to agent 0's observations; the viewer publishes.

    ``at``: (identity, endpoint, mode) of each rogue session.  Clients of the router (the
    client topology), or in the peer topology clients attached straight to the world's or
    agent 0's own endpoint (only that process's rules stand between them and it) and a peer
    through the router that links to every process directly."""

    def __init__(self, certs, at: list[tuple[str, str, str | None]]) -> None:
        self.certs, self.at = certs, at
        self.stop = threading.Event()
        self.seen: dict[str, int] = {}
        self.forged = 0
        self.ticks: list[int] = []
        self.errors: list[str] = []
        self.peer_links = 0  # the most peers a rogue peer session was linked to at once

    def count(self, what):
        def cb(sample):
            if what.startswith("agent-1 reads") and not str(sample.key_expr).endswith("/obs"):
                return  # its own puts come back to its own wildcard subscriber, locally
            self.seen[what] = self.seen.get(what, 0) + 1
            if what == "state":
                tick = msgpack.unpackb(sample.payload.to_bytes()).get("tick")
                if tick == 10**9:
                    self.seen["fake-state"] = self.seen.get("fake-state", 0) + 1
                else:
                    self.ticks.append(tick)

        return cb

    def run(self) -> None:
        try:
            self._run()
        except Exception as exc:
            self.errors.append(repr(exc))

    def _run(self) -> None:
        root = f"wolfpack/{RUN}"
        with contextlib.ExitStack() as stack:
            a1s, viewers, peers = [], [], []
            for ident, endpoint, mode in self.at:
                listen = [f"tls/127.0.0.1:{free_port()}"] if mode == "peer" else []
                s = stack.enter_context(
                    open_as(self.certs / f"{ident}.json5", endpoint, mode, listen)
                )
                (a1s if ident == "agent-1" else viewers).append(s)
                if mode == "peer":
                    peers.append(s)
            for a1 in a1s:
                a1.declare_subscriber(f"{root}/world/state", self.count("state"))
                for key in (f"{root}/agent/0/obs", f"{root}/agent/*/obs", f"{root}/**"):
                    a1.declare_subscriber(key, self.count(f"agent-1 reads {key}"))
            for viewer in viewers:
                viewer.declare_subscriber(f"{root}/agent/0/obs", self.count("viewer reads obs 0"))
            while not self.stop.is_set():
                for s in peers:
                    self.peer_links = max(self.peer_links, len(list(s.info.peers_zid())))
                tick = self.ticks[-1] if self.ticks else 0
                for t in (tick, tick + 1, MARKED + tick):
                    for action in range(5):
                        # valid acts for the current tick (accepted if they got through) and
                        # marked ones far in the future, which the world would count apart
                        forged = Act.pack(t, (action,), None)  # a valid act of today
                        for s in (*a1s, *viewers):
                            s.put(f"{root}/agent/0/act", forged)
                            self.forged += 1
                fake = WorldState(tick=10**9, episode=0, step=0, world="grid",
                                  observation=(1,) * 6, rewards=(0.0, 0.0), terminated=False,
                                  truncated=False, frame={}).encode()  # fmt: skip
                for viewer in viewers:
                    viewer.put(f"{root}/world/state", fake)
                    viewer.put(f"{root}/world/episode", msgpack.packb({"v": 1}))
                time.sleep(0.002)


def _certs(tmp_path, topology: str) -> tuple[Path, str, dict[str, str]]:
    """``wolfpack certs`` for RUN on free ports: the directory, the router's endpoint and (peer
    topology) where each identity listens."""
    certs = tmp_path / "certs"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    peers = {}
    args = ["certs", "--run", RUN, "--out", str(certs), "--endpoint", endpoint]
    if topology == "peer":
        peers = {i: f"tls/127.0.0.1:{free_port()}" for i in identity_names([0, 1])[1:]}
        args += ["--peer", *(a for i, e in peers.items() for a in ("--peer-endpoint", f"{i}={e}"))]
    r = run_wolfpack(*args, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    return certs, endpoint, peers


def _attacked_run(tmp_path, topology: str, at, certs, endpoint) -> tuple[Rogues, str, int]:
    """``up --secure --certs`` of RUN (20 episodes, seed 3) with the rogue sessions ``at``
    flooding it; (the rogues, up's output, up's exit code)."""
    up = subprocess.Popen(
        wolfpack_argv("up", "--secure", "--certs", str(certs), "--spec", str(PAPER),
                      "--episodes", "20", "--seed", "3", "--run", RUN, "--runs-dir",
                      str(tmp_path), "--listen", endpoint, "--no-progress"),
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONPATH": str(PAPER.parents[2])},
    )  # fmt: skip
    try:
        wait_for_port(int(endpoint.rpartition(":")[2]))
        for _, ep, _mode in at:  # a peer's own listener is up before it joins
            if ep != endpoint:
                wait_for_port(int(ep.rpartition(":")[2]), timeout=60)
    except BaseException:
        up.kill()
        raise
    rogues = Rogues(certs, at)
    thread = threading.Thread(target=rogues.run)
    thread.start()
    try:
        out, _ = up.communicate(timeout=240)
    finally:
        rogues.stop.set()
        thread.join(30)
        if up.poll() is None:
            up.kill()
    return rogues, out, up.returncode


@pytest.mark.multiprocess
@pytest.mark.parametrize("topology", ["client", "peer"])
def test_a_secure_run_under_attack_gives_the_same_snapshots_as_plain(tmp_path, topology):
    """Client topology: the rogues are clients of the router.  Peer topology: clients attached
    straight to the world's and agent 0's own endpoints (only that process's rules stand
    between them and it), and peers through the router that link to every process."""
    certs, endpoint, peers = _certs(tmp_path, topology)
    assert stat.S_IMODE(os.stat(certs / "agent-0.json5").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(certs / "ca.key").st_mode) == 0o600
    conf = json.loads((certs / "world.json5").read_text().split("\n", 1)[1])
    assert conf["mode"] == topology
    if topology == "client":
        at = [("agent-1", endpoint, None), ("viewer", endpoint, None)]
    else:
        at = [("agent-1", peers["world"], "client"), ("agent-1", peers["agent-0"], "client"),
              ("agent-1", endpoint, "peer"), ("viewer", peers["world"], "client"),
              ("viewer", endpoint, "peer")]  # fmt: skip
    rogues, out, code = _attacked_run(tmp_path, topology, at, certs, endpoint)
    assert code == 0, out
    assert not rogues.errors, rogues.errors

    # the rogue sessions were connected and allowed what their identity may do ...
    assert len(rogues.ticks) > 100, rogues.seen
    assert rogues.seen.get("viewer reads obs 0", 0) > 100, rogues.seen
    assert rogues.forged > 1000
    if topology == "peer":  # the rogue peers linked to the run's processes directly
        assert rogues.peer_links >= 4, rogues.peer_links
    # ... and nothing else: agent 1 never saw agent 0's observations, the viewer's fake
    # states reached no one, and the world never saw a forged act (no duplicates, no drops)
    assert "fake-state" not in rogues.seen, rogues.seen
    for key in ("agent/0/obs", "agent/*/obs", "**"):
        seen = rogues.seen.get(f"agent-1 reads wolfpack/{RUN}/{key}", 0)
        assert seen == 0, f"agent 1 read {seen} samples of {key}"
    run = RunDir(tmp_path / RUN)
    world = json.loads((run.path / "world-0.stats.json").read_text())
    assert "act/future-tick" not in world["drops"], world["drops"]  # no marked act got in
    assert_clean_world(world)

    local = train_locally(tmp_path, "plain", 20, 3)
    assert_same_snapshots(run, local)
    assert strip_greedy(run.read_episodes()) == strip_greedy(local.read_episodes())

    # a client without a certificate, or with one of another CA, cannot connect at all, to
    # the router or (peer topology) to a process's own endpoint: the router and the world
    # listen again with their configs, where a client of the run gets in
    other = make_certs(RUN, tmp_path / "other-ca", agents=[0, 1], router_endpoint=endpoint)
    with contextlib.ExitStack() as stack:
        stack.enter_context(zenoh.open(make_config(certs / "router.json5")))
        if peers:
            world_conf = make_config(certs / "world.json5")
            world_conf.insert_json5("connect/endpoints", "[]")
            stack.enter_context(zenoh.open(world_conf))
        for ep in [endpoint, *([peers["world"]] if peers else [])]:
            open_as(certs / "viewer.json5", ep, "client").close()
            with pytest.raises(zenoh.ZError):
                zenoh.open(make_config(mode="client", connect=[ep]))
            with pytest.raises(zenoh.ZError):
                open_as(other["agent-0"], ep, "client")
            with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
                zenoh.open(make_config(mode="client", connect=["tcp/" + ep.partition("/")[2]]))


@pytest.mark.multiprocess
def test_in_the_peer_topology_each_process_enforces_its_own_rules(tmp_path):
    """The control of the test above: the world's config without its rules (the router keeps
    all of its own).  The same rogue client attached to the world's own endpoint now gets
    agent 0's forged acts in, marked ones included: the refusals of the peer topology are
    the world's own, not the router's."""
    certs, endpoint, peers = _certs(tmp_path, "peer")
    path = certs / "world.json5"
    head, body = path.read_text().split("\n", 1)
    conf = json.loads(body)
    conf["access_control"]["enabled"] = False
    path.write_text(head + "\n" + json.dumps(conf))
    rogues, out, code = _attacked_run(
        tmp_path, "peer", [("agent-1", peers["world"], "client")], certs, endpoint
    )
    assert not rogues.errors, rogues.errors
    assert rogues.forged > 1000 and len(rogues.ticks) > 100, rogues.seen
    world = json.loads((tmp_path / RUN / "world-0.stats.json").read_text())
    # forged acts reached the world: the marked ones dropped as future ticks, and the run
    # itself no longer the plain run's (the world took agent 0's action from the rogue)
    assert world["drops"].get("act/future-tick", 0) > 0, (code, world["drops"], out[-2000:])


def test_access_rules_deny_by_default_and_name_each_identity():
    acl = access_rules("r1", identity_names([0, 1]))
    assert acl["default_permission"] == "deny"
    assert [s["cert_common_names"] for s in acl["subjects"]] == [
        ["world"], ["agent-0"], ["agent-1"], ["approximator"], ["viewer"]
    ]  # fmt: skip
    puts = {
        r["id"].split(":")[0]: r["key_exprs"]
        for r in acl["rules"]
        if r["messages"] == ["put"] and r["flows"] == ["ingress"]
    }
    assert puts["agent-1"] == ["wolfpack/r1/agent/1/act", "wolfpack/r1/agent/1/snapshot"]
    assert puts["world"] == [
        "wolfpack/r1/agent/*/obs", "wolfpack/r1/world/state", "wolfpack/r1/world/states",
        "wolfpack/r1/world/episode", "wolfpack/r1/world/evaluation", "wolfpack/r1/world/history",
    ]  # fmt: skip
    assert puts["approximator"] == ["wolfpack/r1/approximator/answers"]
    assert "viewer" not in puts


def test_a_peers_rules_name_every_other_identity_and_the_router_as_a_relay(tmp_path):
    """The peer topology's configs: each identity listens on its own endpoint, connects to the
    router, and carries the rules of every identity but itself (deny by default, the same
    grants as the router's), the router's being the union of every identity's."""
    ends = {i: f"tls/127.0.0.1:{7500 + k}" for k, i in enumerate(identity_names([0, 1])[1:])}
    paths = make_certs("r1", tmp_path, agents=[0, 1], router_endpoint="tls/127.0.0.1:7447",
                       peers={"agent-1": ends["agent-1"]})  # fmt: skip
    manifest = json.loads((tmp_path / "certs.json").read_text())
    assert manifest["topology"] == "peer"
    assert manifest["peer_endpoints"]["agent-1"] == ends["agent-1"]
    assert manifest["peer_endpoints"]["world"] == "tls/localhost:7448"  # the default
    conf = json.loads(paths["world"].read_text().split("\n", 1)[1])
    assert conf["mode"] == "peer" and conf["listen"]["endpoints"] == ["tls/localhost:7448"]
    assert conf["connect"]["endpoints"] == ["tls/127.0.0.1:7447"]
    assert conf["scouting"]["multicast"]["enabled"] is False
    acl = conf["access_control"]
    assert acl["default_permission"] == "deny"
    assert [s["id"] for s in acl["subjects"]] == ["agent-0", "agent-1", "approximator",
                                                 "viewer", "router"]  # fmt: skip
    assert all(s["link_protocols"] == ["tls"] for s in acl["subjects"])
    router_acl = access_rules("r1", identity_names([0, 1]))
    mine = {r["id"]: r for r in acl["rules"]}
    for rule in router_acl["rules"]:  # another identity's grants: the router's very rules
        if not rule["id"].startswith("world:"):
            assert mine[rule["id"]] == rule
    assert not any(r.startswith("world:") for r in mine)
    relay_puts = mine["router:put"]["key_exprs"]
    assert "wolfpack/r1/agent/*/act" in relay_puts and "wolfpack/r1/agent/*/obs" in relay_puts
    # an agent's peer config: the world may send it observations, agent 0 only its own keys
    a1 = json.loads(paths["agent-1"].read_text().split("\n", 1)[1])["access_control"]
    rules = {r["id"]: r["key_exprs"] for r in a1["rules"]}
    assert rules["agent-0:put"] == ["wolfpack/r1/agent/0/act", "wolfpack/r1/agent/0/snapshot"]
    assert "wolfpack/r1/agent/*/obs" in rules["world:put"]
    assert "viewer:put" not in rules
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((tmp_path / "agent-1.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]

    for bad, why in (({"world": "tls/0.0.0.0:7448"}, "listens everywhere"),
                     ({"world": "tcp/10.0.0.1:7448"}, "tls/HOST:PORT"),
                     ({"agent-7": "tls/10.0.0.7:7448"}, "no peer identity")):  # fmt: skip
        with pytest.raises(ValueError, match=why):
            make_certs("r1", tmp_path / "bad", agents=[0, 1], peers=bad)


def test_certs_peer_says_where_each_identity_listens(tmp_path):
    r = run_wolfpack("certs", "--run", "r2", "--out", str(tmp_path / "c"), "--peer",
                     "--peer-endpoint", "agent-0=tls/10.0.0.20:7448", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "(peers)" in r.stdout and "listens on tls/10.0.0.20:7448" in r.stdout, r.stdout
    r = run_wolfpack("certs", "--run", "r2", "--out", str(tmp_path / "d"),
                     "--peer-endpoint", "agent-0", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2 and "IDENTITY=tls/HOST:PORT" in r.stderr, r.stderr


def _evaluation_run(tmp_path, run: str, *args: str):
    from test_evaluation_bus import spec_with_timeout
    from test_faults import Up

    spec = spec_with_timeout(tmp_path, 5.0)  # loaded machines: answers, not fallbacks
    up = Up(tmp_path, run, "--spec", str(spec), "--episodes", "30", "--seed", "3",
            "--evaluate", "bottom-row", *args)  # fmt: skip
    code = up.finish(240)
    return code, up.text(), tmp_path / run


@pytest.mark.multiprocess
def test_a_secure_evaluation_gives_the_plain_runs_figures(tmp_path):
    """up --secure --evaluate: the world may ask the service to fit (the grants come from
    the key table), every ask is answered, and every figure equals the plain run's."""
    code, out, secure = _evaluation_run(tmp_path, "sec", "--secure")
    assert code == 0, out
    code, out_plain, plain = _evaluation_run(tmp_path, "plain")
    assert code == 0, out_plain
    ev = {k: json.loads((d / "eval-bottom-row.json").read_text()) for k, d in
          (("secure", secure), ("plain", plain))}  # fmt: skip
    for k in ev:
        assert [f["method"] for f in ev[k]["fits"]] == ["kernel", "mlp"], (k, ev[k]["fits"])
        assert ev[k]["error"] is None
        for i in (0, 1):
            stats = json.loads(((secure if k == "secure" else plain) /
                                f"agent-{i}.stats.json").read_text())  # fmt: skip
            assert stats["evaluation"]["fallbacks"] == {} and stats["evaluation"]["answered"] > 0
    fields = ("delivered", "steps_by_start", "delivered_by_start", "approximator_share")
    print("\nmethod | plain delivered | secure delivered | plain answered | secure answered")
    for s, p in zip(ev["secure"]["methods"], ev["plain"]["methods"], strict=True):
        assert {f: s[f] for f in fields} == {f: p[f] for f in fields}, s["method"]
        print(f"{s['method']} | {p['delivered']}/56 | {s['delivered']}/56 | "
              f"{p['approximator_share']:.1%} | {s['approximator_share']:.1%}")  # fmt: skip
    assert "EVALUATION FAILED" not in out


@pytest.mark.multiprocess
def test_an_evaluation_whose_models_cannot_be_fitted_fails_the_run(tmp_path):
    """The same secure run with a router whose rules deny the world's fit query (an ACL
    edited by hand, or a stale one): up says so first and exits 1, and report.md says so on
    its first lines; no pass is played without models (its rows would be the tables')."""
    certs = tmp_path / "certs"
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    r = run_wolfpack("certs", "--run", "denied", "--out", str(certs), "--endpoint", endpoint,
                     cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    router = certs / "router.json5"
    head, body = router.read_text().split("\n", 1)
    conf = json.loads(body)
    for rule in conf["access_control"]["rules"]:
        if rule["id"] == "world:query":
            rule["key_exprs"].remove("wolfpack/denied/approximator/fit")
    router.write_text(head + "\n" + json.dumps(conf))
    from test_evaluation_bus import spec_with_timeout

    spec = spec_with_timeout(tmp_path, 5.0)
    up = subprocess.run(
        wolfpack_argv("up", "--secure", "--certs", str(certs), "--spec", str(spec),
                      "--episodes", "30", "--seed", "3", "--run", "denied", "--runs-dir",
                      str(tmp_path), "--listen", endpoint, "--no-progress",
                      "--evaluate", "bottom-row"),
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
        env={**os.environ, "PYTHONPATH": str(PAPER.parents[2])},
    )  # fmt: skip
    assert up.returncode == 1, up.stdout + up.stderr
    assert "EVALUATION FAILED: the approximator fitted no models" in up.stdout, up.stdout
    assert "wolfpack up: the evaluation failed" in up.stderr
    assert "[world] exited with code 3" not in up.stdout and "restart 1/" not in up.stdout
    report = (tmp_path / "denied" / "report.md").read_text().splitlines()
    assert report[2].startswith("**The evaluation `eval-bottom-row.json` failed"), report[:4]
    ev = json.loads((tmp_path / "denied" / "eval-bottom-row.json").read_text())
    assert ev["methods"] == [], ev["methods"]  # no rows that are the tables' own
