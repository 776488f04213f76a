"""Faults during real `wolfpack up` runs: crashed, hung and restarted processes, a failing
disk, a writer killed mid-write.  Every run ends with the clean run's snapshots, byte for
byte.  The measured detection and recovery times are printed (the README's fault table)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import psutil
import pytest
import zenoh

from bus.net import free_port, wait_for_port
from bus.session import make_config
from storage.rundir import RunDir, atomic_write

from conftest import PAPER, sigint_default, wolfpack_argv
from test_distributed import assert_same_snapshots, strip_greedy, train_locally


class Up:
    """A background `wolfpack up` and handles on its children."""

    def __init__(self, tmp_path: Path, run: str | None, *args: str) -> None:
        """``run``: the run's name; None with ``--resume DIR`` in ``args`` (its own)."""
        self.port = free_port()
        self.run = RunDir(tmp_path / run if run else args[list(args).index("--resume") + 1])
        self.log = tmp_path / (f"{run}.log" if run else f"{self.run.path.name}.resumed.log")
        named = ("--run", run, "--runs-dir", str(tmp_path)) if run else ()
        self.proc = subprocess.Popen(
            wolfpack_argv("up", *named, "--listen", f"tcp/127.0.0.1:{self.port}",
                          "--no-progress", *args),
            cwd=tmp_path, stdout=self.log.open("w"), stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONPATH": str(PAPER.parents[2])}, start_new_session=True,
            preexec_fn=sigint_default,
        )  # fmt: skip

    def episodes(self) -> int:
        p = self.run.path / "episodes.jsonl"
        return len(p.read_text().splitlines()) if p.is_file() else 0

    def episodes_at_the_fault(self) -> int:
        """Episodes done when the child just killed stopped the run (a killed agent or world
        completes no tick; one in flight is written within moments): on a loaded machine
        the run may have gone on for a few episodes between the wait and the kill."""
        time.sleep(0.2)
        return self.episodes()

    def wait_episodes(self, n: int, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while self.episodes() < n:
            assert self.proc.poll() is None, self.text()
            assert time.monotonic() < deadline, f"not {n} episodes after {timeout}s"
            time.sleep(0.01)

    def child(self, name: str) -> psutil.Process:
        role, _, ident = name.partition("-")
        for c in psutil.Process(self.proc.pid).children():
            cmd = c.cmdline()
            if role in cmd and (not ident or cmd[cmd.index("--id") + 1] == ident):
                return c
        raise AssertionError(f"no {name} child")

    def text(self) -> str:
        return self.log.read_text()

    def finish(self, timeout: float = 180) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:  # a hung run: stop it and every child it started
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)


def spec_with(tmp_path: Path, **supervision) -> Path:
    text = PAPER.read_text().split("[supervision]")[0]
    text += "[supervision]\n" + "".join(f"{k} = {v}\n" for k, v in supervision.items())
    p = tmp_path / "spec.toml"
    p.write_text(text)
    return p


@pytest.mark.multiprocess
def test_crashes_and_hangs_during_a_run_give_the_clean_runs_snapshots(tmp_path):
    """One run, four faults in turn: agent 1 killed mid-episode, agent 0 hung for 2 s, the
    world killed mid-episode, the router killed; the launcher restarts what crashed."""
    up = Up(tmp_path, "faults", "--spec", str(PAPER), "--episodes", "50", "--seed", "4")
    table = {}
    up.wait_episodes(13)
    time.sleep(0.05)  # mid-episode
    killed = time.monotonic()
    up.child("agent-1").send_signal(signal.SIGKILL)
    table["agent killed"] = ("agent 1 rejoined", killed, up.episodes_at_the_fault())

    up.wait_episodes(17)
    agent0 = up.child("agent-0")
    stopped = time.monotonic()
    agent0.send_signal(signal.SIGSTOP)
    time.sleep(2.0)
    agent0.send_signal(signal.SIGCONT)
    table["agent hung 2 s"] = ("no answer from agents [0]", stopped, None)

    up.wait_episodes(25)
    time.sleep(0.05)
    killed = time.monotonic()
    up.child("world").send_signal(signal.SIGKILL)
    table["world killed"] = ("resume", killed, up.episodes_at_the_fault())

    up.wait_episodes(33)
    killed = time.monotonic()
    up.child("router").send_signal(signal.SIGKILL)
    time.sleep(0.2)
    wait_for_port(up.port)
    router_back = time.monotonic() - killed

    assert up.finish() == 0, up.text()
    local = train_locally(tmp_path, "clean", 50, 4)
    assert_same_snapshots(up.run, local)
    assert strip_greedy(up.run.read_episodes()) == strip_greedy(local.read_episodes())

    restarts = json.loads((up.run.path / "restarts.json").read_text())
    assert restarts == {"agent-1": 1, "world": 1, "router": 1}, restarts
    events = up.run.read_recoveries()
    print("\nfault | detected after | recovered after | episodes redone")
    for fault, (cause, at, episode) in table.items():
        ev = next((e for e in events if e["cause"] == cause), None)
        assert ev is not None, (cause, events)
        detected = f"{ev['lost_at'] - at:.3f} s" if ev["lost_at"] else "on restart"
        redone = episode - ev["to_episode"] if episode is not None else 0
        if episode is not None:  # the newest checkpoint (every 10) before the fault
            ok = {10 * (episode // 10)} | ({episode - 10} if episode % 10 == 0 else set())
            assert ev["to_episode"] in ok, (episode, ev)
        print(f"{fault} | {detected} | {ev['resumed_at'] - at:.3f} s | {redone}")
    print(f"router killed | at once (child exit) | listening again after {router_back:.3f} s | 0")


@pytest.mark.multiprocess
def test_a_failing_disk_is_named_and_loses_nothing_earlier(tmp_path):
    """agent 0's directory turns read-only mid-run: the run fails naming the file it could
    not write; once the disk is back, --resume finishes with the clean run's snapshots."""
    agent_dir = tmp_path / "disk" / "agent-0"
    agent_dir.mkdir(parents=True)
    subprocess.run(["mount", "--bind", str(agent_dir), str(agent_dir)], check=True)
    try:
        spec = spec_with(tmp_path, restarts=1, backoff=0.1)
        up = Up(tmp_path, "disk", "--spec", str(spec), "--episodes", "30", "--seed", "6")
        up.wait_episodes(12)
        subprocess.run(["mount", "-o", "remount,bind,ro", str(agent_dir)], check=True)
        assert up.finish() == 1, up.text()
        out = up.text()
        assert "agent-0 exited with code 1 after 1 restarts" in out, out
        assert f"cannot write {agent_dir}/snapshot-e000020.msgpack: Read-only file system" in out
        subprocess.run(["mount", "-o", "remount,bind,rw", str(agent_dir)], check=True)
    finally:
        subprocess.run(["umount", str(agent_dir)], check=False)
    assert (agent_dir / "snapshot-e000010.msgpack").is_file()  # what was written is whole
    up.run.read_snapshot(0, 10)

    resumed = subprocess.run(
        wolfpack_argv("up", "--resume", str(up.run.path), "--listen",
                      f"tcp/127.0.0.1:{free_port()}", "--no-progress"),
        cwd=tmp_path, capture_output=True, text=True, timeout=180,
        env={**os.environ, "PYTHONPATH": str(PAPER.parents[2])},
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "rolled back to episode 10" in resumed.stdout, resumed.stdout
    local = train_locally(tmp_path, "clean", 30, 6)
    assert_same_snapshots(up.run, local)
    assert strip_greedy(up.run.read_episodes()) == strip_greedy(local.read_episodes())


WRITER = """
import sys
from pathlib import Path
from storage.rundir import atomic_write
path = Path(sys.argv[1])
print("writing", flush=True)
atomic_write(path, b"N" * (256 << 20))
print("done", flush=True)
"""


def test_a_writer_killed_mid_write_leaves_the_previous_file_whole(tmp_path):
    """SIGKILL while the new bytes are going into the temporary file (it exists and is not
    full yet, and the writer has not said it is done): the old file is whole, the new one
    never replaced it."""
    path = tmp_path / "checkpoint.bin"
    atomic_write(path, b"old checkpoint")
    full = 256 << 20
    killed = []
    for fraction in (0.0, 0.3, 0.7):
        for _attempt in range(5):  # a loaded machine may let the write finish unseen: again
            size = _kill_writer_at(tmp_path, path, fraction * full)
            assert path.read_bytes() == b"old checkpoint"
            left = {tmp: tmp.stat().st_size for tmp in tmp_path.glob(".checkpoint.bin.*.tmp")}
            if size is not None:
                # killed writing: the new bytes went into one temporary file, which stays
                # with at least the bytes seen before the kill, all of them the new content
                ((tmp, n),) = left.items()
                assert size <= n <= full, (size, n)
                with tmp.open("rb") as f:
                    head = f.read(1 << 16)
                    f.seek(max(0, n - (1 << 16)))
                    assert set(head + f.read()) == {ord("N")}
                killed.append(size)
            for tmp in left:
                tmp.unlink()
            if size is not None:
                break
    assert len(killed) == 3, killed  # each point of the write was reached and killed


def _kill_writer_at(tmp_path: Path, path: Path, at: float) -> int | None:
    """Start the writer, SIGKILL it once its temporary file holds more than ``at`` bytes but
    not all; that size, or None if the write got to its end first."""
    p = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(PAPER.parents[2])},
    )  # fmt: skip
    try:
        assert p.stdout.readline().strip() == "writing"
        while p.poll() is None:
            tmps = list(tmp_path.glob(".checkpoint.bin.*.tmp"))
            size = tmps[0].stat().st_size if tmps else -1
            if size >= 256 << 20:
                return None
            if size > at:
                p.send_signal(signal.SIGKILL)
                p.wait(30)
                assert p.stdout.read() == ""  # it never got to "done"
                return size
        return None
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(30)


def kill_after_the_last_episode(up: Up, agent: int) -> None:
    """SIGKILL agent ``agent`` after the run's last episode, before its process exits: as soon
    as the world announces the final episode on world/episode (every last answer is in).
    The agent leaves on that same message, so the kill is sent from the subscriber's callback
    to a process found beforehand (found after the message, on a loaded machine the agent
    had sometimes exited already)."""
    final = threading.Event()
    deadline = time.monotonic() + 150
    while True:  # the agent process, while it is surely running
        with contextlib.suppress(AssertionError, psutil.Error):
            child = up.child(f"agent-{agent}")
            break
        assert up.proc.poll() is None, up.text()
        assert time.monotonic() < deadline, f"no agent-{agent} after 150 s"
        time.sleep(0.05)

    def on_episode(sample) -> None:
        with contextlib.suppress(ValueError):
            if msgpack.unpackb(sample.payload.to_bytes()).get("final") and not final.is_set():
                child.send_signal(signal.SIGKILL)
                final.set()

    conf = make_config(mode="client", connect=[f"tcp/127.0.0.1:{up.port}"])
    wait_for_port(up.port)
    with zenoh.open(conf) as z:
        z.declare_subscriber(f"wolfpack/{up.run.path.name}/world/episode", on_episode)
        while not final.wait(0.1):
            assert up.proc.poll() is None, up.text()
            assert time.monotonic() < deadline, "no final episode after 150 s"


@pytest.mark.multiprocess
def test_an_agent_killed_after_the_last_episode_is_not_restarted(tmp_path):
    """Killed in the window after training's last episode: the run is complete (every final
    snapshot was on disk before the world heard the last answers), so up does not restart it,
    exits 0, and the snapshots are the clean run's, the final one numbered too."""
    up = Up(tmp_path, "late", "--spec", str(PAPER), "--episodes", "23", "--seed", "2")
    kill_after_the_last_episode(up, 0)
    assert up.finish(120) == 0, up.text()
    out = up.text()
    assert "[agent-0] exited with code -9 after the run's last episode; not restarted" in out
    assert "restart 1/" not in out and not (up.run.path / "restarts.json").exists(), out
    report = json.loads((up.run.path / "report.json").read_text())
    assert report["left_after_training"] == {"agent-0": -9}
    assert up.run.read_checkpoints()[23] > 0  # the run's end is its last checkpoint
    local = train_locally(tmp_path, "clean", 23, 2)
    assert_same_snapshots(up.run, local)
    assert (up.run.agent_dir(0) / "snapshot-e000023.msgpack").is_file()
