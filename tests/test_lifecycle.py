"""A run owns its directory and its processes (issue 22): no process of a run outlives its
``up`` (kill -9 included), one writer per run directory, a finished run is never rewritten
by a resume, an unreachable endpoint is named within seconds, an evaluation without its
approximator fails and says why, a report spans a resumed run.  Real processes, real Zenoh,
free ports."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import psutil
import pytest
import zenoh
from test_evaluation_bus import TRACE, FirstEvalObs, client
from test_faults import Up

from bus.net import free_port, wait_for_port
from storage.lock import WriterLock
from storage.rundir import RunDir

from conftest import PAPER, child_env, run_wolfpack, wolfpack_argv
from test_distributed import assert_same_snapshots, strip_greedy, train_locally

pytestmark = pytest.mark.multiprocess


def family(proc: subprocess.Popen) -> list[psutil.Process]:
    """Every process ``proc`` started, and theirs."""
    return psutil.Process(proc.pid).children(recursive=True)


def kill_9(up: Up) -> tuple[list[psutil.Process], float]:
    """SIGKILL ``up`` (not its children); its children, and how long until all were gone."""
    children = family(up.proc)
    assert children, up.text()
    up.proc.send_signal(signal.SIGKILL)
    up.proc.wait(10)
    t0 = time.monotonic()
    alive = children
    while alive and time.monotonic() - t0 < 5.0:
        time.sleep(0.02)
        alive = [p for p in alive if running(p)]
    gone_after = time.monotonic() - t0
    left = []
    for p in alive:  # orphans of a build that leaves them: the test's to end
        with contextlib.suppress(psutil.Error):
            left.append(" ".join(p.cmdline()[3:6]))
            p.kill()
    assert not alive, f"still running 5 s after kill -9 of up: {left}"
    return children, gone_after


def running(p: psutil.Process) -> bool:
    """Not ended: an ended orphan may stay a zombie until its new parent reaps it (a
    container's init may never), and a zombie has ended."""
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def resume(tmp_path: Path, run: RunDir, *args: str, timeout: float = 240) -> tuple[int, str]:
    r = subprocess.run(
        wolfpack_argv("up", "--resume", str(run.path), "--listen",
                      f"tcp/127.0.0.1:{free_port()}", "--no-progress", *args),
        cwd=tmp_path, capture_output=True, text=True, timeout=timeout,
        env={**os.environ, "PYTHONPATH": str(PAPER.parents[2])},
    )  # fmt: skip
    return r.returncode, r.stdout + r.stderr


def wait_for(up: Up, text: str, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while text not in up.text():
        assert up.proc.poll() is None, up.text()
        assert time.monotonic() < deadline, f"no {text!r} after {timeout}s:\n{up.text()}"
        time.sleep(0.05)


def files_of(run: RunDir) -> dict[str, str]:
    return {
        str(p.relative_to(run.path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run.path.rglob("*"))
        if p.is_file()
    }


# -- no orphans ------------------------------------------------------------------------------
@pytest.mark.parametrize("phase", ["start-up", "training"])
def test_kill_9_of_up_leaves_no_process_and_a_resume_gives_the_clean_snapshots(tmp_path, phase):
    """kill -9 of ``up`` while its world waits for the agents (start-up) or mid-training:
    within 5 s no process of the run is left (each child follows its parent: PDEATHSIG and a
    watch on its pid); ``up --resume`` then finishes with local training's snapshots, and
    its report spans both world processes (bus figures and steps/s over the whole training)."""
    up = Up(tmp_path, "orphans", "--spec", str(PAPER), "--episodes", "20", "--seed", "5")
    if phase == "start-up":
        wait_for(up, "waiting for agents")
    else:
        up.wait_episodes(12, timeout=240)  # a loaded machine starts a run slowly
    _, gone_after = kill_9(up)
    print(f"\nkill -9 of up during {phase}: every child gone after {gone_after:.2f} s")
    lock = json.loads((up.run.path / ".writer.lock").read_text())
    assert lock["pid"] == up.proc.pid and "wolfpack up" in lock["command"]  # left stale

    code, out = resume(tmp_path, up.run)
    assert code == 0, out
    assert "taking over the lock of pid" in out and "which is gone" in out, out
    local = train_locally(tmp_path, "clean", 20, 5)
    assert_same_snapshots(up.run, local)
    assert strip_greedy(up.run.read_episodes()) == strip_greedy(local.read_episodes())
    assert not (up.run.path / ".writer.lock").exists()
    report = json.loads((up.run.path / "report.json").read_text())
    bus, training = report["bus"], report["training"]
    worlds = 2 if phase == "training" else bus["processes"]  # the first may not have served
    assert bus["processes"] == worlds
    assert bus["ticks"] >= training["steps"] + 20, bus  # replayed ticks too
    assert bus["tick_latency_us"]["p50"] is not None and bus["ticks_per_second"] > 0, bus
    assert training["seconds"] == bus["seconds"], (training, bus)  # every world's serving
    assert training["steps_per_second"] == round(training["steps"] / training["seconds"], 1)
    world = json.loads((up.run.path / "world-0.stats.json").read_text())
    if phase == "training":
        assert 0 < world["ticks"] < bus["ticks"], (world["ticks"], bus["ticks"])
        assert bus["seconds"] > world["seconds"]


def test_kill_9_of_up_during_the_evaluation_leaves_no_process_and_resume_evaluates(tmp_path):
    """kill -9 of ``up --evaluate`` at the evaluation's first tick: no process left within
    5 s; the resume goes straight to the evaluation (nothing retrained) and exits 0."""
    up = Up(tmp_path, "evalorphans", "--spec", str(TRACE), "--episodes", "10", "--seed", "3",
            "--evaluate", "bottom-row")  # fmt: skip
    with client(f"tcp/127.0.0.1:{up.port}") as z:
        first = FirstEvalObs(z, "wolfpack/evalorphans")
        assert first.seen.wait(240), up.text()
        _, gone_after = kill_9(up)
    print(f"\nkill -9 of up during the evaluation: every child gone after {gone_after:.2f} s")
    episodes = (up.run.path / "episodes.jsonl").read_bytes()
    assert max(up.run.read_checkpoints()) == 10
    code, out = resume(tmp_path, up.run)
    assert code == 0, out
    assert "steps answered by the approximator" in out and "EVALUATION FAILED" not in out, out
    assert (up.run.path / "episodes.jsonl").read_bytes() == episodes  # nothing retrained
    local = train_spec_locally(tmp_path, "clean", TRACE, 10, 3)
    assert_same_snapshots(up.run, local)


def train_spec_locally(tmp_path: Path, name: str, spec: Path, episodes: int, seed: int) -> RunDir:
    r = run_wolfpack("train", "--local", "--spec", str(spec), "--episodes", str(episodes),
                     "--seed", str(seed), "--run", name, "--runs-dir", str(tmp_path),
                     "--no-progress", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return RunDir(tmp_path / name)


def test_a_world_or_agent_whose_router_and_peers_are_gone_exits_with_an_error(tmp_path, procs):
    """A world waiting for its agents and an agent (a client of the router: no direct link to
    the world) waiting for its world: their router is killed, no peer is left, and each stops
    with an error naming where the router was."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = procs.start("router", "router", "--listen", endpoint)
    wait_for_port(port)
    procs.start("world", "world", "--spec", str(PAPER), "--run", "alone", "--runs-dir",
                str(tmp_path), "--connect", endpoint)  # fmt: skip
    procs.start("agent", "agent", "--id", "0", "--run", "other", "--runs-dir", str(tmp_path),
                "--connect", endpoint, "--mode", "client")  # fmt: skip
    deadline = time.monotonic() + 60
    while not ("waiting for agents" in procs.log("world") and "asking" in procs.log("agent")):
        assert time.monotonic() < deadline, procs.log("world") + procs.log("agent")
        time.sleep(0.1)
    router.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    for name in ("world", "agent"):
        assert procs.wait(name, 40) == 1, procs.log(name)
        took = time.monotonic() - killed
        err = procs.log(name).strip().splitlines()[-1]
        assert err.startswith("wolfpack: error: ") and "lost every link" in err, err
        assert endpoint in err, err
        print(f"\n{name} stopped {took:.1f} s after its router was killed: {err}")


def test_up_refuses_a_router_it_did_not_start(tmp_path, procs, router):
    """Something listens on up's port already: a clear error at once, nothing joined."""
    r = run_wolfpack("up", "--spec", str(PAPER), "--episodes", "3", "--run", "taken",
                     "--runs-dir", str(tmp_path), "--listen", router, "--no-progress",
                     cwd=tmp_path, timeout=60)  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"wolfpack: error: {router} is taken" in r.stderr, r.stderr
    assert "[world]" not in r.stdout and not (tmp_path / "taken").exists()


# -- one writer per run directory --------------------------------------------------------------
def test_two_writers_of_one_run_the_second_is_refused_naming_the_first(tmp_path, procs, router):
    """A world holds run ``busy`` (waiting for its agents); a second writer of the same run,
    even with --overwrite, is refused with the holder's pid, host, command and start, and
    changes nothing; once the holder is killed (-9) its lock is stale and taken over."""
    world = procs.start("world", "world", "--spec", str(PAPER), "--episodes", "5", "--run",
                        "busy", "--runs-dir", str(tmp_path), "--connect", router)  # fmt: skip
    run = RunDir(tmp_path / "busy")
    deadline = time.monotonic() + 60
    while "waiting for agents" not in procs.log("world"):
        assert time.monotonic() < deadline and world.poll() is None, procs.log("world")
        time.sleep(0.05)
    before = files_of(run)
    holder = json.loads((run.path / ".writer.lock").read_text())
    assert holder["pid"] == world.pid and "wolfpack world --run busy" in holder["command"]
    seconds = [
        ("train", "--local", "--spec", str(PAPER), "--episodes", "3", "--overwrite"),
        ("up", "--spec", str(PAPER), "--episodes", "3", "--overwrite",
         "--listen", f"tcp/127.0.0.1:{free_port()}", "--no-progress"),
        ("world", "--spec", str(PAPER), "--overwrite", "--connect", router),
    ]  # fmt: skip
    for cmd, *args in seconds:
        r = run_wolfpack(cmd, "--run", "busy", "--runs-dir", str(tmp_path), *args,
                         cwd=tmp_path, timeout=60)  # fmt: skip
        assert r.returncode == 2, (cmd, r.stdout + r.stderr)
        err = [line for line in r.stderr.splitlines() if line.startswith("wolfpack: error:")]
        assert len(err) == 1, r.stderr
        for part in (f"{run.path} is being written by pid {world.pid} on {holder['host']}",
                     "wolfpack world --run busy", f"since {holder['since']}"):  # fmt: skip
            assert part in err[0], err[0]
    assert files_of(run) == before  # the second writers touched nothing

    world.send_signal(signal.SIGKILL)
    world.wait(10)
    r = run_wolfpack("train", "--local", "--spec", str(PAPER), "--episodes", "3", "--run",
                     "busy", "--runs-dir", str(tmp_path), "--overwrite", "--no-progress",
                     cwd=tmp_path, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert f"taking over the lock of pid {world.pid}" in r.stderr and "which is gone" in r.stderr
    assert len(run.read_episodes()) == 3 and not (run.path / ".writer.lock").exists()


def test_a_run_name_in_use_is_refused_and_overwrite_starts_it_from_nothing(tmp_path):
    """train --local over an existing run: refused without --overwrite; with it, nothing of
    the old run is left (no snapshot-e20 beside a 10-episode run, no old evaluation)."""
    train_locally(tmp_path, "reused", 20, 1)
    run = RunDir(tmp_path / "reused")
    (run.path / "eval-bottom-row.json").write_text("{}")  # an evaluation of the old run
    before = files_of(run)
    args = ("train", "--local", "--spec", str(PAPER), "--episodes", "10", "--seed", "1",
            "--run", "reused", "--runs-dir", str(tmp_path), "--no-progress")  # fmt: skip
    r = run_wolfpack(*args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert f"{run.path} already holds a finished run: `wolfpack up --resume {run.path}` " in (
        r.stderr
    ), r.stderr
    assert "--overwrite starts it again from nothing" in r.stderr, r.stderr
    assert files_of(run) == before
    r = run_wolfpack(*args, "--overwrite", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert not (run.path / "eval-bottom-row.json").exists()
    assert sorted(p.name for p in run.agent_dir(0).glob("snapshot-e*")) == [
        "snapshot-e000010.msgpack"
    ]
    assert_same_snapshots(run, train_locally(tmp_path, "fresh", 10, 1))


def test_the_spec_is_written_once_and_a_world_under_up_reads_it_as_written(tmp_path, router):
    """Whoever creates a run writes its spec.toml, once; a world given the run's lock by its
    supervisor (as ``up`` gives it) reads the file as written and never writes it again (it
    did: re-parsed and re-written, a hand-kept comment lost and the file replaced)."""
    run = RunDir(tmp_path / "once")
    text = "# the run's spec, as up wrote it\n" + PAPER.read_text().replace(
        'name = "grid-paper"', 'name = "once"'
    )
    log = tmp_path / "world.log"
    with WriterLock(run.path).acquire("wolfpack up --run once") as lock:
        run.write_spec(text)
        written = (run.path / "spec.toml").stat()
        with open(log, "w") as out:
            world = subprocess.Popen(
                wolfpack_argv("world", "--spec", str(run.path / "spec.toml"), "--run", "once",
                              "--runs-dir", str(tmp_path), "--connect", router),
                cwd=tmp_path, stdout=out, stderr=subprocess.STDOUT,
                env={**child_env(), **lock.handed_down()}, pass_fds=[lock.fd],
            )  # fmt: skip
        try:
            deadline = time.monotonic() + 60
            while "waiting for agents" not in log.read_text():
                assert world.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.05)
        finally:
            world.terminate()
            world.wait(30)
    after = (run.path / "spec.toml").stat()
    assert (run.path / "spec.toml").read_text() == text, log.read_text()
    assert (after.st_ino, after.st_mtime_ns) == (written.st_ino, written.st_mtime_ns)


# -- a resume never rewrites a run -------------------------------------------------------------
def test_a_resume_of_a_complete_run_exits_0_and_changes_no_file(tmp_path):
    """``up --resume`` of a finished distributed run and of a finished ``train --local`` run,
    twice each: exit 0, the report printed, every file byte-identical; flags that would
    change the spec are an error, and a world resumed by hand takes the run's own spec."""
    r = run_wolfpack("up", "--spec", str(PAPER), "--episodes", "10", "--seed", "2", "--run",
                     "done", "--runs-dir", str(tmp_path), "--listen",
                     f"tcp/127.0.0.1:{free_port()}", "--no-progress", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    train_locally(tmp_path, "local", 10, 2)
    for name in ("done", "local"):
        run = RunDir(tmp_path / name)
        before = files_of(run)
        report = json.loads((run.path / "report.json").read_text())
        for _ in range(2):
            code, out = resume(tmp_path, run, timeout=60)
            assert code == 0, out
            assert "is complete: nothing to resume" in out and "Traceback" not in out, out
            assert f"training steps           {report['training']['steps']:,}" in out, out
            assert files_of(run) == before, name
        changes = ((("--episodes", "100"), "run.episodes 10 -> 100"),
                   (("--seed", "7"), "run.seed 2 -> 7"),
                   (("--spec", str(TRACE)), "learner.trace_lambda 0.0 -> 0.5"))  # fmt: skip
        for flags, change in changes:
            code, out = resume(tmp_path, run, *flags, timeout=60)
            assert code == 2, out
            assert "a resume continues the run as it was specified" in out and change in out
            assert files_of(run) == before, name
    # a world resumed by hand: the run's spec, not the default one; flags may not change it
    done = RunDir(tmp_path / "done")
    before = files_of(done)
    r = run_wolfpack("world", "--run", "done", "--runs-dir", str(tmp_path), "--resume",
                     "--episodes", "100", "--connect", f"tcp/127.0.0.1:{free_port()}",
                     cwd=tmp_path, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "run.episodes 10 -> 100" in r.stderr, r.stderr
    assert files_of(done) == before


# -- failures that name what failed, fast ------------------------------------------------------
UNREACHED = {
    "world": ("world", "--spec", str(PAPER), "--run", "w", "--runs-dir", "runs"),
    "agent": ("agent", "--id", "0", "--run", "gone", "--runs-dir", "runs"),
    "approximator": ("approximator", "--run", "gone", "--runs-dir", "runs"),
    "viewer": ("viewer", "--run", "gone", "--save", "v.rrd", "--runs-dir", "runs"),
    "query": ("query", "--run", "gone", "--state", "3,1,0,6,1,0"),
    "fit": ("fit", "--run", "gone"),
    "eval --bus": ("eval", "--run", "gone", "--bus", "--runs-dir", "runs"),
}


@pytest.mark.parametrize("command", sorted(UNREACHED))
def test_an_unreachable_endpoint_is_named_within_10_s(tmp_path, command):
    """Every command that joins a bus, pointed at a port nobody listens on: one error line
    naming the endpoint, exit 1, within 10 s (a peer gives up once the endpoint has refused
    connections for 2 s; a client at once).  Timed from the session's opening (its DEBUG
    line), so that a loaded machine's slow interpreter start does not count; from the
    process's start too, loosely."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = RunDir(tmp_path / "runs" / "gone")  # eval's run: only its spec is read first
    run.write_spec((PAPER.read_text()).replace('name = "grid-paper"', 'name = "gone"'))
    t0 = time.monotonic()
    p = subprocess.Popen(
        wolfpack_argv("--log-level", "DEBUG", *UNREACHED[command], "--connect", endpoint),
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(PAPER.parents[2])},
    )  # fmt: skip
    opened, lines = None, []
    for line in p.stderr:
        lines.append(line.rstrip("\n"))
        if opened is None and "opening a Zenoh session" in line:
            opened = time.monotonic()
    code = p.wait(60)
    ended = time.monotonic()
    errors = [line for line in lines if line.startswith("wolfpack: error: ")]
    assert code == 1, lines
    assert len(errors) == 1 and not any(" ERROR " in line for line in lines), lines
    assert f"cannot reach {endpoint}" in errors[0], lines
    assert opened is not None, lines
    print(f"\n{command}: {ended - opened:.1f} s from the session's opening "
          f"({ended - t0:.1f} s from the start): {errors[0]}")  # fmt: skip
    assert ended - opened < 10, f"{command}: {ended - opened:.1f} s to say {errors[0]!r}"
    assert ended - t0 < 60
    if command == "world":  # a world that never reached its bus began no run: the name is free
        assert not (tmp_path / "runs" / "w").exists()


def test_world_evaluate_without_an_approximator_fails_and_says_why(tmp_path, procs, router):
    """``world --evaluate`` started by hand with its agents and no approximator service: it
    trains, then stops the evaluation before its passes (no rows equal to the tables'), exits
    3 with one error saying no service answered; ``up`` refuses --evaluate with
    --no-approximator at once."""
    common = ("--run", "noservice", "--runs-dir", str(tmp_path), "--connect", router)
    procs.start("world", "world", "--spec", str(TRACE), "--episodes", "4", *common,
                "--evaluate", "bottom-row", "--approximator-timeout", "2")  # fmt: skip
    for i in (0, 1):
        procs.start(f"agent-{i}", "agent", "--id", str(i), *common)
    t0 = time.monotonic()
    assert procs.wait("world", 120) == 3, procs.log("world")
    for i in (0, 1):
        assert procs.wait(f"agent-{i}", 60) == 0, procs.log(f"agent-{i}")
    last = procs.log("world").strip().splitlines()[-1]
    assert last.startswith("wolfpack: error: the evaluation failed: ") and (
        "no approximator service on wolfpack/noservice" in last
    ), last
    ev = json.loads((tmp_path / "noservice" / "eval-bottom-row.json").read_text())
    assert ev["methods"] == [] and "no approximator service" in ev["error"], ev
    print(f"\nworld --evaluate without a service: exit 3 after {time.monotonic() - t0:.1f} s")

    r = run_wolfpack("up", "--spec", str(TRACE), "--run", "x", "--runs-dir", str(tmp_path),
                     "--evaluate", "bottom-row", "--no-approximator", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2 and "--evaluate needs the approximator service" in r.stderr
    assert not (tmp_path / "x").exists()


def test_an_error_is_printed_once(tmp_path):
    """An agent that cannot join: one error line (not a log line and then the error)."""
    r = run_wolfpack("agent", "--id", "0", "--run", "r", "--connect",
                     f"tcp/127.0.0.1:{free_port()}", "--mode", "client", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 1
    lines = [line for line in r.stderr.splitlines() if "cannot reach" in line]
    assert len(lines) == 1 and lines[0].startswith("wolfpack: error: "), r.stderr


def test_a_session_check_names_the_endpoint_not_a_timeout():
    """The session helper: a peer with nowhere to link fails in link_wait seconds."""
    from bus.session import make_config, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match=f"cannot reach {endpoint} within 1s"):
        open_session(make_config(mode="peer", connect=[endpoint]), link_wait=1.0)
    assert time.monotonic() - t0 < 5
    assert zenoh  # the real library, no stand-in
