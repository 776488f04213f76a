"""In-process training: determinism, the run directory, the CLI, and that learning works."""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from deploy.local import train_local
from deploy.report import draw_path
from deploy.spec import SpecError, load_spec, spec_from_dict
from learner import WoLFPHC
from storage.rundir import RunDir
from world.grid import load_layout

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "deploy" / "specs" / "grid-paper.toml"


def small(episodes=12, seed=0):
    return load_spec(PAPER).with_overrides(seed=seed, episodes=episodes, name="t")


def test_same_spec_and_seed_give_byte_identical_snapshots(tmp_path):
    a, b, c = RunDir(tmp_path / "a"), RunDir(tmp_path / "b"), RunDir(tmp_path / "c")
    train_local(small(), a)
    train_local(small(), b)
    train_local(small(seed=1), c)
    for i in range(2):
        assert a.read_snapshot(i) == b.read_snapshot(i)
        assert a.read_snapshot(i) != c.read_snapshot(i)
    assert a.read_episodes() == b.read_episodes()


def test_run_directory_contents(tmp_path):
    spec = small(episodes=20)
    rd = RunDir(tmp_path / "run")
    result = train_local(spec, rd)
    assert load_spec(rd.path / "spec.toml").digest() == spec.digest()
    episodes = rd.read_episodes()
    assert [e["episode"] for e in episodes] == list(range(20))
    assert set(episodes[0]) >= {"episode", "steps", "returns", "delivered", "greedy_delivered"}
    assert all(len(e["returns"]) == 2 for e in episodes)
    report = json.loads((rd.path / "report.json").read_text())
    assert report == json.loads(json.dumps(result.report))
    assert report["training"]["steps"] == sum(e["steps"] for e in episodes)
    # numbered snapshots every K = 10 episodes, and the latest
    for i in range(2):
        names = sorted(p.name for p in rd.agent_dir(i).iterdir())
        assert names == ["snapshot-e000010.msgpack", "snapshot-e000020.msgpack", "snapshot.msgpack"]
        learner = WoLFPHC.from_snapshot(rd.read_snapshot(i))
        assert learner.episodes == 20
        assert learner.n_states == result.robots[i].learner.n_states


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_wolf_phc_learns_to_deliver_on_the_paper_grid(seed):
    report = train_local(small(episodes=100, seed=seed)).report
    g = report["greedy"]
    assert g["delivered"], report["convergence"]
    assert g["optimal_steps"] == 11
    assert 11 <= g["steps"] <= 40
    assert report["training"]["deliveries"] >= 40
    conv = report["convergence"]
    assert 1 <= conv["episodes_to_first_greedy_delivery"] <= conv["episodes_to_stable_greedy"]
    # the path drawn on the map (the paper's Figure 4) ends with the target in the home row
    rows = draw_path(load_layout("paper"), g["path"]).splitlines()
    assert len(rows) == 7 and all(len(r.split()) == 8 for r in rows)
    assert "t" in rows[0].split() and rows[1].split()[1:4] == ["#", "#", "#"]
    assert rows[6].split()[1] in ("a", "+") and rows[6].split()[6] in ("b", "+")


def test_eligibility_trace_reading_learns_faster_on_average():
    def first(spec):
        return train_local(spec).report["convergence"]["episodes_to_first_greedy_delivery"]

    base = small(episodes=100)
    traced = replace(base, learner=replace(base.learner, trace_lambda=0.5))
    a = [first(base.with_overrides(seed=s)) or 101 for s in range(4)]
    b = [first(traced.with_overrides(seed=s)) or 101 for s in range(4)]
    assert sum(b) < sum(a)


def test_spec_errors_are_clear(tmp_path):
    with pytest.raises(SpecError, match="unknown key"):
        spec_from_dict({"learner": {"alpah": 0.1}})
    with pytest.raises(SpecError, match="unknown table"):
        spec_from_dict({"lerner": {}})
    with pytest.raises(SpecError, match="should be int"):
        spec_from_dict({"world": {"max_steps": "many"}})
    with pytest.raises(SpecError, match="delta_lose"):
        spec_from_dict({"learner": {"delta_win": 0.5, "delta_lose": 0.1}})
    with pytest.raises(SpecError, match="run name"):
        spec_from_dict({"run": {"name": "a/b"}})
    with pytest.raises(SpecError, match="not found"):
        load_spec(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\n")
    with pytest.raises(SpecError, match="not valid TOML"):
        load_spec(bad)


def test_resolved_spec_round_trips_through_toml(tmp_path):
    spec = small()
    p = tmp_path / "s.toml"
    p.write_text(spec.to_toml())
    assert load_spec(p) == spec


def wolfpack(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )


def test_cli_train_local(tmp_path):
    r = wolfpack(
        "train",
        "--local",
        "--spec",
        str(PAPER),
        "--episodes",
        "5",
        "--run",
        "cli",
        "--runs-dir",
        str(tmp_path),
        "--no-progress",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert "exact optimum 11" in r.stdout
    rd = RunDir(tmp_path / "cli")
    assert len(rd.read_episodes()) == 5 and rd.read_snapshot(0)
    # what the command leaves is train_local's, byte for byte (the tests that compare a
    # distributed run with local training call train_local in their own process)
    same = RunDir(tmp_path / "same")
    train_local(load_spec(PAPER).with_overrides(episodes=5, name="cli"), same)
    for i in (0, 1):
        files = sorted(p.name for p in rd.agent_dir(i).glob("snapshot*.msgpack"))
        assert files == sorted(p.name for p in same.agent_dir(i).glob("snapshot*.msgpack"))
        for f in files:
            assert (rd.agent_dir(i) / f).read_bytes() == (same.agent_dir(i) / f).read_bytes()
    assert rd.read_episodes() == same.read_episodes()


def test_cli_errors_and_help(tmp_path):
    r = wolfpack("train", "--local", "--spec", "missing.toml", cwd=tmp_path)
    assert r.returncode == 2 and "spec not found" in r.stderr
    r = wolfpack("train", "--local", "--run", "bad/name", cwd=tmp_path)
    assert r.returncode == 2 and "run name" in r.stderr
    for cmd in ([], ["train"], ["layout"]):
        r = wolfpack(*cmd, "--help", cwd=tmp_path)
        assert r.returncode == 0 and "usage: wolfpack" in r.stdout
    r = wolfpack("layout", "paper", cwd=tmp_path)
    assert r.returncode == 0 and "exact optimum from the start with 2 agents: 11" in r.stdout
