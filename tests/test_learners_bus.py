"""Every learner over the bus: world and agent processes of each kind (one router for all)
leave the snapshots `train --local` leaves for the same spec and seed, byte for byte; so do
a replicated run through an agent's crash (its learner restored from a checkpoint of its
kind) and the arena with a hysteretic learner (`wolfpack up`)."""

from __future__ import annotations

import signal
import time
from dataclasses import replace
from pathlib import Path

import pytest
from test_faults import Up

from bus.net import free_port, wait_for_port
from deploy.spec import load_spec
from learner import KINDS, load_learner, with_kind
from learner.snapshot import snapshot_format
from storage.rundir import RunDir

from conftest import ROOT, Procs, run_wolfpack
from test_distributed import assert_same_snapshots

SPECS = ROOT / "deploy" / "specs"


def learner_spec(tmp_path: Path, base: str, name: str, *, every: int = 10, **world) -> Path:
    """``base`` (a built-in spec) with a learner of kind ``name`` (the shared keys kept),
    snapshots every ``every`` episodes, and ``world`` changes."""
    spec = load_spec(SPECS / f"{base}.toml")
    spec = replace(
        spec,
        learner=with_kind(spec.learner, name),
        world=replace(spec.world, **world),
        snapshots=replace(spec.snapshots, every=every),
    )
    path = tmp_path / f"{base}-{name}.toml"
    path.write_text(spec.to_toml())
    assert load_spec(path) == spec
    return path


def train_local(tmp_path: Path, spec: Path, run: str, *args: str) -> RunDir:
    r = run_wolfpack("train", "--local", "--spec", str(spec), *args, "--run", run,
                     "--runs-dir", str(tmp_path), "--no-progress", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    return RunDir(tmp_path / run)


def without_greedy(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if not k.startswith("greedy")} for r in records]


def assert_kind(run: RunDir, name: str, agents: int = 2) -> None:
    for i in range(agents):
        data = run.read_snapshot(i)
        assert snapshot_format(data) == KINDS[name].format
        assert type(load_learner(data)) is KINDS[name].learner


@pytest.fixture(scope="module")
def shared_router(tmp_path_factory):
    """One `wolfpack router` for every run of this module (runs are apart by their name)."""
    procs = Procs(tmp_path_factory.mktemp("router"))
    port = free_port()
    try:
        procs.start("router", "router", "--listen", f"tcp/127.0.0.1:{port}")
        wait_for_port(port)
        yield f"tcp/127.0.0.1:{port}"
    finally:
        procs.stop_all()


@pytest.mark.multiprocess
@pytest.mark.parametrize("name", list(KINDS))
def test_every_learner_over_the_bus_equals_local(tmp_path, procs, shared_router, name):
    """30 grid episodes (grid-paper-trace: eligibility traces), a snapshot every 10: agent 0
    is given the spec, agent 1 takes the world's (the [learner] kind through world/info)."""
    spec = learner_spec(tmp_path, "grid-paper-trace", name)
    args = ["--episodes", "30", "--seed", "5"]
    common = ["--run", f"bus-{name}", "--runs-dir", str(tmp_path), "--connect", shared_router]
    procs.start("world", "world", "--spec", str(spec), *args, *common)
    procs.start("agent-0", "agent", "--id", "0", "--spec", str(spec), *args, *common)
    procs.start("agent-1", "agent", "--id", "1", *common)
    for child in ("world", "agent-0", "agent-1"):
        assert procs.wait(child, 180) == 0, procs.log(child)
    dist = RunDir(tmp_path / f"bus-{name}")
    local = train_local(tmp_path, spec, "local", *args)
    assert_same_snapshots(dist, local)
    assert without_greedy(dist.read_episodes()) == without_greedy(local.read_episodes())
    assert_kind(dist, name)


@pytest.mark.multiprocess
def test_a_replicated_phc_run_through_a_crash_equals_local(tmp_path):
    """R = 2 (a trace per replica), a checkpoint every 2 episodes of each replica: agent 1
    is killed mid-run, `up` restarts it with its PHC learner loaded from its checkpoint."""
    spec = learner_spec(tmp_path, "grid-paper-trace", "phc", every=2, replicas=2)
    common = ["--spec", str(spec), "--episodes", "24", "--seed", "2"]
    up = Up(tmp_path, "dist", *common, "--no-approximator")
    up.wait_episodes(10)
    time.sleep(0.05)
    up.child("agent-1").send_signal(signal.SIGKILL)
    assert up.finish() == 0, up.text()
    local = train_local(tmp_path, spec, "local", *common[2:])
    assert_same_snapshots(up.run, local)
    assert "agent 1 rejoined" in {e["cause"] for e in up.run.read_recoveries()}
    assert_kind(up.run, "phc")


@pytest.mark.multiprocess
def test_the_arena_with_a_hysteretic_learner_over_the_bus_equals_local(tmp_path):
    """arena-learn (local observations, shaping, traces) with hysteretic learners, briefly:
    6 episodes of at most 150 steps, `up` without the approximator; its report reads the
    learners back from their snapshots."""
    spec = learner_spec(tmp_path, "arena-learn", "hysteretic", every=3, max_steps=150)
    args = ["--spec", str(spec), "--episodes", "6", "--seed", "1", "--runs-dir", str(tmp_path),
            "--no-progress"]  # fmt: skip
    r = run_wolfpack("up", *args, "--run", "dist", "--no-approximator",
                     "--listen", f"tcp/127.0.0.1:{free_port()}", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "distributed" in r.stdout
    local = train_local(tmp_path, spec, "local", *args[2:6])
    dist = RunDir(tmp_path / "dist")
    assert_same_snapshots(dist, local)
    assert without_greedy(dist.read_episodes()) == without_greedy(local.read_episodes())
    assert_kind(dist, "hysteretic")


def test_a_q_learners_run_is_evaluated_with_the_kernel_fitted_on_its_tables(tmp_path):
    """`wolfpack eval` reads a Q-learner's snapshots (no pi table) back as learners and as
    the kernel's training data."""
    spec = learner_spec(tmp_path, "grid-paper", "q")
    train_local(tmp_path, spec, "q-run", "--episodes", "20", "--seed", "3")
    r = run_wolfpack("eval", "--run", "q-run", "--runs-dir", str(tmp_path), "--method", "kernel",
                     cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "kernel" in r.stdout and "/56" in r.stdout
    assert (tmp_path / "q-run" / "eval-bottom-row.json").is_file()
