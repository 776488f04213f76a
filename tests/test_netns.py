"""A run spread over "hosts" made of Linux network namespaces: a router host R (router and
world) and two robot hosts A0 and A1, each linked to R by its own veth pair and /30 subnet and
each with its own runs directory, as if they were separate machines.  Needs root."""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import psutil
import pytest

from storage.rundir import RunDir

from conftest import PAPER, wolfpack_argv
from test_distributed import assert_clean_world, strip_greedy, train_locally

pytestmark = [pytest.mark.netns, pytest.mark.multiprocess]

RUN = "netns"
PORT = 7447
SEED = 2
# our namespaces: wp-<8 hex>-r, wp-<8 hex>-a0, wp-<8 hex>-a1; veths: wp<8 hex>r<i>/a<i>
NS_RE = re.compile(r"^wp-([0-9a-f]{8})-(r|a[01])$")
LINK_RE = re.compile(r"^wp([0-9a-f]{8})[ra][01]$")
TAG = "wolfpack-test-netns"
TAG_RE = re.compile(rf"^{TAG} pid=(\d+) start=(\d+)$")
STALE_UNTAGGED_S = 120.0


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and r.returncode != 0:
        raise AssertionError(f"ip {' '.join(args)} failed ({r.returncode}): {r.stderr.strip()}")
    return r


def namespaces() -> list[str]:
    out = ip("-j", "netns", "list").stdout.strip()
    return [n["name"] for n in json.loads(out)] if out else []


def pids_in(ns: str) -> list[int]:
    return [int(p) for p in ip("netns", "pids", ns, check=False).stdout.split()]


def owner_tag() -> str:
    return f"{TAG} pid={os.getpid()} start={int(psutil.Process().create_time())}"


def owner_alive(tag: str) -> bool:
    m = TAG_RE.match(tag)
    if m is None:
        return False
    pid, start = int(m[1]), int(m[2])
    try:
        return int(psutil.Process(pid).create_time()) == start
    except psutil.Error:
        return False


def is_leftover(ns: str) -> bool:
    """A namespace of our pattern left by an earlier run of this test: its owner (tagged on
    its lo) is gone, or it has no tag and is old; never one with processes inside."""
    if pids_in(ns):
        return False
    r = ip("-j", "-n", ns, "link", "show", "lo", check=False)
    tag = json.loads(r.stdout)[0].get("ifalias", "") if r.returncode == 0 and r.stdout else ""
    if tag:
        return tag.startswith(TAG) and not owner_alive(tag)
    try:
        age = time.time() - Path("/run/netns", ns).stat().st_mtime
    except OSError:
        return False
    return age > STALE_UNTAGGED_S


def remove_leftovers() -> None:
    live_suffixes = set()
    for ns in namespaces():
        m = NS_RE.match(ns)
        if m is None:
            continue
        if is_leftover(ns):
            ip("netns", "del", ns, check=False)
        else:
            live_suffixes.add(m[1])
    # veths are created inside the namespaces and die with them; one left in the root
    # namespace without a namespace of its run is ours to remove
    for link in json.loads(ip("-j", "link", "show").stdout or "[]"):
        m = LINK_RE.match(link["ifname"])
        if m is not None and m[1] not in live_suffixes:
            ip("link", "del", link["ifname"], check=False)


def stop_pids(pids: list[int], timeout: float = 10.0) -> None:
    procs = []
    for pid in pids:
        with contextlib.suppress(psutil.Error):
            p = psutil.Process(pid)
            p.terminate()
            procs.append(p)
    _, alive = psutil.wait_procs(procs, timeout=timeout)
    for p in alive:
        with contextlib.suppress(psutil.Error):
            p.kill()
    psutil.wait_procs(alive, timeout=5)


@dataclass
class Hosts:
    suffix: str
    r: str = ""
    agents: list[str] = field(default_factory=list)  # the namespace of agent i
    r_links: list[str] = field(default_factory=list)  # R's end of agent i's link
    r_addrs: list[str] = field(default_factory=list)  # R's address on agent i's link

    @property
    def all(self) -> list[str]:
        return [self.r, *self.agents]

    def endpoint(self, i: int) -> str:
        return f"tcp/{self.r_addrs[i]}:{PORT}"

    def argv(self, ns: str, *args: str) -> list[str]:
        return ["ip", "netns", "exec", ns, *wolfpack_argv(*args)]


PROBE = """
import socket, sys, time
host, port, want, deadline = sys.argv[1], int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
deadline += time.monotonic()
while True:
    try:
        socket.create_connection((host, port), timeout=1).close()
        got = "open"
    except ConnectionRefusedError:
        got = "refused"
    except OSError as exc:
        got = f"error: {exc}"
    if got == want or time.monotonic() > deadline:
        print(got)
        sys.exit(got != want)
    time.sleep(0.1)
"""


def tcp_probe(ns: str, host: str, want: str, timeout: float = 10.0) -> str:
    """From inside ``ns``, connect to host:PORT until the outcome is ``want`` ("open" or
    "refused"; "refused" proves the link: the peer's TCP stack answered)."""
    r = subprocess.run(
        ["ip", "netns", "exec", ns, sys.executable, "-c", PROBE, host, str(PORT), want,
         str(timeout)],
        capture_output=True, text=True, timeout=timeout + 20,
    )  # fmt: skip
    got = r.stdout.strip() or r.stderr.strip()
    assert r.returncode == 0, f"{ns} -> {host}:{PORT}: wanted {want}, got {got}"
    return got


def build(h: Hosts, tag: str) -> None:
    h.r = f"wp-{h.suffix}-r"
    h.agents = [f"wp-{h.suffix}-a{i}" for i in range(2)]
    for ns in h.all:
        ip("netns", "add", ns)
        ip("-n", ns, "link", "set", "lo", "alias", tag)
        ip("-n", ns, "link", "set", "lo", "up")
    for i, ns in enumerate(h.agents):
        r_link, a_link = f"wp{h.suffix}r{i}", f"wp{h.suffix}a{i}"
        ip("link", "add", r_link, "netns", h.r, "type", "veth", "peer", "name", a_link,
           "netns", ns)  # fmt: skip
        r_addr = f"10.77.{i}.1"
        ip("-n", h.r, "addr", "add", f"{r_addr}/30", "dev", r_link)
        ip("-n", ns, "addr", "add", f"10.77.{i}.2/30", "dev", a_link)
        ip("-n", h.r, "link", "set", r_link, "up")
        ip("-n", ns, "link", "set", a_link, "up")
        h.r_links.append(r_link)
        h.r_addrs.append(r_addr)
    # nothing listens yet: a refused connection proves each link and each lo works
    tcp_probe(h.r, "127.0.0.1", "refused")
    for i, ns in enumerate(h.agents):
        tcp_probe(ns, h.r_addrs[i], "refused")
    # the robots are isolated from each other: only R is reachable
    r = subprocess.run(
        ["ip", "netns", "exec", h.agents[0], sys.executable, "-c", PROBE, "10.77.1.2",
         str(PORT), "refused", "0"],
        capture_output=True, text=True, timeout=20,
    )  # fmt: skip
    assert r.returncode != 0 and "error" in r.stdout, r.stdout + r.stderr


def teardown(h: Hosts) -> None:
    mine = [ns for ns in namespaces() if NS_RE.match(ns) and h.suffix in ns]
    for ns in mine:
        stop_pids(pids_in(ns))  # only processes this test started can be in them
    for ns in mine:
        ip("netns", "del", ns, check=False)
    for link in json.loads(ip("-j", "link", "show").stdout or "[]"):
        if LINK_RE.match(link["ifname"]) and h.suffix in link["ifname"]:
            ip("link", "del", link["ifname"], check=False)
    left = [ns for ns in namespaces() if h.suffix in ns]
    assert not left, f"namespaces left behind: {left}"


@pytest.fixture
def hosts(procs):
    """R, A0 and A1, linked and checked; removed again (processes first) whatever happens."""
    remove_leftovers()
    h = Hosts(secrets.token_hex(4))
    try:
        build(h, owner_tag())
        yield h
    finally:
        procs.stop_all()
        teardown(h)


def all_logs(procs) -> str:
    return "".join(f"\n----- {name} -----\n{procs.log(name)}" for name, _ in procs.procs)


def start_run(tmp_path: Path, procs, h: Hosts, episodes: int, *extra_world: str) -> None:
    """Router and world on R, agent 0 (Zenoh client) on A0, agent 1 (Zenoh peer) on A1."""
    host_dirs = {"r": tmp_path / "host-r", 0: tmp_path / "host-a0", 1: tmp_path / "host-a1"}
    for d in host_dirs.values():
        d.mkdir()
    common = ["--spec", str(PAPER), "--episodes", str(episodes), "--seed", str(SEED),
              "--run", RUN]  # fmt: skip
    router = ["router", "--listen", f"tcp/0.0.0.0:{PORT}", "--run", RUN]
    procs.start("router", argv=h.argv(h.r, *router, "--runs-dir", str(host_dirs["r"])))
    tcp_probe(h.r, "127.0.0.1", "open", timeout=15)
    for i, ns in enumerate(h.agents):
        tcp_probe(ns, h.r_addrs[i], "open", timeout=15)
    world = ["world", *common, "--runs-dir", str(host_dirs["r"])]
    procs.start(
        "world", argv=h.argv(h.r, *world, "--connect", f"tcp/127.0.0.1:{PORT}", *extra_world)
    )
    for i, ns in enumerate(h.agents):
        mode = ["--mode", "client"] if i == 0 else []  # agent 1: the default, peer
        procs.start(f"agent-{i}", argv=h.argv(
            ns, "agent", "--id", str(i), *common, "--runs-dir", str(host_dirs[i]),
            "--connect", h.endpoint(i), *mode, "--world-timeout", "5",
        ))  # fmt: skip


def wait_all(procs, names: list[str], timeout: float) -> dict[str, int | None]:
    """Exit codes of ``names`` (None: still running after ``timeout`` seconds)."""
    p = dict(procs.procs)
    deadline = time.monotonic() + timeout
    codes: dict[str, int | None] = {}
    for name in names:
        try:
            codes[name] = p[name].wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            codes[name] = None
    return codes


def stop_router(procs) -> int | None:
    router = dict(procs.procs)["router"]
    with contextlib.suppress(ProcessLookupError):
        os.killpg(router.pid, signal.SIGTERM)
    try:
        return router.wait(10)
    except subprocess.TimeoutExpired:
        return None


def test_training_across_namespaces_gives_the_same_snapshots_as_local(tmp_path, procs, hosts):
    start_run(tmp_path, procs, hosts, 12)
    codes = wait_all(procs, ["world", "agent-0", "agent-1"], 60)
    assert codes == {"world": 0, "agent-0": 0, "agent-1": 0}, f"{codes}{all_logs(procs)}"
    # the router serves until it is told to stop; SIGTERM is its clean shutdown (143)
    assert stop_router(procs) == 143, all_logs(procs)

    local = train_locally(tmp_path, "local", 12, SEED)
    for i in range(2):
        remote = RunDir(tmp_path / f"host-a{i}" / RUN).agent_dir(i)
        names = sorted(p.name for p in remote.glob("snapshot*.msgpack"))
        local_names = sorted(p.name for p in local.agent_dir(i).glob("snapshot*.msgpack"))
        assert names and names == local_names, f"agent {i}: {names} vs {local_names}"
        for name in names:
            same = (remote / name).read_bytes() == (local.agent_dir(i) / name).read_bytes()
            assert same, f"agent {i}: {name} differs from local training{all_logs(procs)}"
        # a robot host holds only its own robot's files
        assert not (tmp_path / f"host-a{i}" / RUN / f"agent-{1 - i}").exists()

    world_dir = RunDir(tmp_path / "host-r" / RUN)
    episodes = world_dir.read_episodes()
    assert len(episodes) == 12, all_logs(procs)
    assert strip_greedy(episodes) == strip_greedy(local.read_episodes())
    stats = json.loads((world_dir.path / "world-0.stats.json").read_text())
    assert stats["episodes"] == 12, stats
    assert_clean_world(stats)
    assert (world_dir.path / "router-0.stats.json").is_file()


def wait_for_log(procs, name: str, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while text not in procs.log(name):
        assert time.monotonic() < deadline, f"no {text!r} from {name}{all_logs(procs)}"
        assert dict(procs.procs)[name].poll() is None, f"{name} exited{all_logs(procs)}"
        time.sleep(0.1)


def test_a_cut_link_stops_the_world_and_the_cut_off_agent(tmp_path, procs, hosts):
    start_run(tmp_path, procs, hosts, 300, "--agent-timeout", "5")
    wait_for_log(procs, "world", "agents are alive; starting", 30)
    episodes = tmp_path / "host-r" / RUN / "episodes.jsonl"
    deadline = time.monotonic() + 20
    while not (episodes.is_file() and episodes.read_text().strip()):
        assert time.monotonic() < deadline, f"no episode ended{all_logs(procs)}"
        time.sleep(0.1)

    cut = time.monotonic()
    ip("-n", hosts.r, "link", "set", hosts.r_links[1], "down")
    p = dict(procs.procs)
    exits: dict[str, float] = {}
    while time.monotonic() - cut < 45 and len(exits) < 3:
        for name in ("world", "agent-0", "agent-1"):
            if name not in exits and p[name].poll() is not None:
                exits[name] = time.monotonic() - cut
        time.sleep(0.05)
    codes = {name: p[name].poll() for name in ("world", "agent-0", "agent-1")}
    print(f"after the cut: exits {exits}, codes {codes}")

    assert "world" in exits, f"the world still runs 45s after the cut{all_logs(procs)}"
    assert codes["world"] not in (0, None), all_logs(procs)
    # its last word (the error it exits with) names the agent that was cut off
    assert re.search(r"error: .*\bagent 1\b", procs.log("world")), all_logs(procs)
    assert "agent 0 left" not in procs.log("world"), all_logs(procs)
    assert "agent-1" in exits, f"agent 1 still runs 45s after the cut{all_logs(procs)}"
    assert codes["agent-1"] not in (0, None), all_logs(procs)
    assert "world left" in procs.log("agent-1"), all_logs(procs)
    # agent 0 sees the world leave for good and gives up after its --world-timeout
    assert "agent-0" in exits, f"agent 0 still runs 45s after the cut{all_logs(procs)}"
    assert codes["agent-0"] not in (0, None), all_logs(procs)


def test_a_network_cut_of_seconds_changes_nothing(tmp_path, procs, hosts):
    """Agent 1's link goes down for 4 s mid-run (within the Zenoh lease): the world resends
    until the link is back, and the run ends with local training's snapshots."""
    start_run(tmp_path, procs, hosts, 30)
    wait_for_log(procs, "world", "agents are alive; starting", 30)
    episodes = tmp_path / "host-r" / RUN / "episodes.jsonl"
    deadline = time.monotonic() + 30
    while not (episodes.is_file() and len(episodes.read_text().splitlines()) >= 3):
        assert time.monotonic() < deadline, f"no 3 episodes{all_logs(procs)}"
        time.sleep(0.05)
    ip("-n", hosts.r, "link", "set", hosts.r_links[1], "down")
    time.sleep(4.0)
    ip("-n", hosts.r, "link", "set", hosts.r_links[1], "up")
    codes = wait_all(procs, ["world", "agent-0", "agent-1"], 90)
    assert codes == {"world": 0, "agent-0": 0, "agent-1": 0}, f"{codes}{all_logs(procs)}"
    local = train_locally(tmp_path, "local", 30, SEED)
    for i in range(2):
        remote = RunDir(tmp_path / f"host-a{i}" / RUN).agent_dir(i)
        for p in sorted(local.agent_dir(i).glob("snapshot*.msgpack")):
            assert (remote / p.name).read_bytes() == p.read_bytes(), f"agent {i}: {p.name}"
    world_dir = RunDir(tmp_path / "host-r" / RUN)
    assert strip_greedy(world_dir.read_episodes()) == strip_greedy(local.read_episodes())
    stalls = [e for e in world_dir.read_recoveries() if "no answer" in e["cause"]]
    assert stalls, world_dir.read_recoveries()  # the world saw the cut
    print(f"\nnetwork cut 4 s: stalled {stalls[0]['resumed_at'] - stalls[0]['lost_at']:.2f} s")
