"""The smaller promises about a run's files and specs (issue 22, item 6): run files get the
usual mode, a layout file is read beside its spec, the resolved spec's obstacles are its
layout's, built-in specs load by name, certificates are never made over a CA, an evaluation
with no optimum to compare with shows a dash, the approximator's silence is told as it is,
Rerun's footer warning stays out of the output."""

from __future__ import annotations

import os
import re
import stat
import subprocess
import sys
import time

import pytest

from bus.net import free_port, wait_for_port
from deploy.eval_report import MethodResult, format_table
from deploy.local import train_local
from deploy.spec import SpecError, builtin_specs, load_spec
from storage.rundir import RunDir, atomic_write

from conftest import PAPER, child_env, run_wolfpack


def test_run_files_have_the_mode_of_any_new_file(tmp_path):
    """0666 less the umask (0644 under 022), like the PNGs beside them, not mkstemp's 0600."""
    run = RunDir(tmp_path / "modes")
    spec = load_spec(PAPER).with_overrides(episodes=3, name="modes")
    old = os.umask(0o022)
    try:
        train_local(spec, run)
        for name in ("report.json", "spec.toml", "episodes.jsonl", "agent-0/snapshot.msgpack"):
            assert stat.S_IMODE((run.path / name).stat().st_mode) == 0o644, name
        os.umask(0o077)
        atomic_write(tmp_path / "private", b"x")
        assert stat.S_IMODE((tmp_path / "private").stat().st_mode) == 0o600
    finally:
        os.umask(old)


def test_a_layout_file_is_read_beside_its_spec_and_obstacles_are_its_own(tmp_path):
    """A relative layout path is the spec file's neighbour, wherever the command runs; the
    resolved spec holds its absolute path and its obstacle count (not the random layouts'
    6)."""
    lab = tmp_path / "specs"
    lab.mkdir()
    (lab / "lab.toml").write_text(
        "width = 8\nheight = 7\nhome_row = 7\ntarget = [3, 4]\nobstacles = [[2, 2], [6, 3]]\n"
        "starts = [[2, 1], [7, 1]]\n"
    )
    (lab / "lab-spec.toml").write_text('[run]\nname = "lab"\n[world]\nlayout = "lab.toml"\n')
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = run_wolfpack("train", "--local", "--spec", str(lab / "lab-spec.toml"), "--episodes", "2",
                     "--run", "lab", "--runs-dir", str(tmp_path / "runs"), "--no-progress",
                     cwd=elsewhere)  # fmt: skip
    assert r.returncode == 0, r.stderr
    resolved = load_spec(tmp_path / "runs" / "lab" / "spec.toml")
    assert resolved.world.layout == str(lab / "lab.toml")
    assert resolved.world.obstacles == 2
    paper = load_spec("grid-paper")
    assert paper.world.obstacles == len(paper.world.load_layout().obstacles) == 5
    assert load_spec(PAPER.with_name("arena-paper.toml")).world.obstacles is None
    # a spec resolved before this (obstacles = 6 beside the paper layout) still loads
    old = tmp_path / "old.toml"
    old.write_text(PAPER.read_text().replace("[world]\n", "[world]\nobstacles = 6\n"))
    assert load_spec(old).world.obstacles == 5


def test_built_in_specs_load_by_name():
    assert {"grid-paper", "grid-paper-trace", "arena-paper", "arena-learn"} <= set(builtin_specs())
    assert load_spec("grid-paper") == load_spec(PAPER)
    with pytest.raises(SpecError, match=r"spec not found: nope .*grid-paper"):
        load_spec("nope")


def test_eval_and_a_resume_take_a_run_directory_or_a_run_name(tmp_path):
    """``eval --run`` and ``up --resume`` name a run alike: by its directory (runs/NAME)
    or by its name in --runs-dir; neither is a run: one error naming where it looked."""
    runs = tmp_path / "runs"
    spec = load_spec(PAPER).with_overrides(episodes=2, name="named")
    train_local(spec, RunDir(runs / "named"), progress=False)
    for run, where in (("runs/named", ()), ("named", ("--runs-dir", "runs"))):
        r = run_wolfpack("eval", "--run", run, *where, "--method", "qtable", "--png",
                         str(tmp_path / "p.png"), cwd=tmp_path)  # fmt: skip
        assert r.returncode == 0 and "evaluation of named" in r.stdout, r.stdout + r.stderr
        r = run_wolfpack("up", "--resume", run, *where, "--no-progress", "--listen",
                         f"tcp/127.0.0.1:{free_port()}", cwd=tmp_path)  # fmt: skip
        assert r.returncode == 0 and "is complete: nothing to resume" in r.stdout, r.stderr
    for cmd in (("eval", "--run"), ("up", "--resume")):
        r = run_wolfpack(*cmd, "nowhere", "--runs-dir", "runs", cwd=tmp_path)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip() == (
            f"wolfpack: error: no run at {os.path.join('runs', 'nowhere')} (its spec.toml is "
            "missing); give a run directory such as runs/NAME or a run name in --runs-dir (runs)"
        ), r.stderr


def test_certs_refuse_an_existing_ca_and_zero_agents(tmp_path):
    out = tmp_path / "c"
    args = ("certs", "--run", "r", "--out", str(out))
    assert run_wolfpack(*args, cwd=tmp_path).returncode == 0
    ca = (out / "ca.key").read_bytes()
    r = run_wolfpack(*args, cwd=tmp_path)
    assert r.returncode == 2 and f"{out} holds a CA already (ca.pem, ca.key)" in r.stderr, r.stderr
    assert (out / "ca.key").read_bytes() == ca
    r = run_wolfpack(*args, "--overwrite", cwd=tmp_path)
    assert r.returncode == 0 and (out / "ca.key").read_bytes() != ca, r.stderr
    r = run_wolfpack("certs", "--run", "r", "--out", str(tmp_path / "d"), "--agents", "0",
                     cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2 and "--agents: must be >= 1, got 0" in r.stderr
    assert not (tmp_path / "d").exists()


def test_within_2x_is_a_dash_where_the_world_has_no_optimum():
    """The arena has no exact optimum: its share within 2x is unknown, not 0 %; the grid's
    is a share even when nothing delivered."""
    arena = load_spec("arena-paper").world.build(0)
    grid = load_spec("grid-paper").world.build(0)
    rows = []
    for env, method in ((arena, "qtable"), (grid, "kernel")):
        res = MethodResult(method, 1, 0)
        start = env.reference_start()
        res.add(env, start, 40, False, (), 2, {})
        rows.append(res)
    arena_row, grid_row = rows
    assert arena_row.to_dict()["within_2x"] is None and grid_row.to_dict()["within_2x"] == 0.0
    table = format_table(rows, "t").splitlines()
    assert re.search(r"\(  0\.0 %\)\s+-\s", table[2]), table
    assert re.search(r"\(  0\.0 %\)\s+0\.0 %", table[3]), table


@pytest.mark.multiprocess
def test_query_and_fit_say_no_service_answers_when_none_does(tmp_path, procs, router):
    """No approximator service on the run: the query ends at once, and says so (not "no
    reply within 5s" after 0.3 s)."""
    for cmd, extra in (("query", ("--state", "-1,1,0,6,1,0")), ("fit", ())):
        t0 = time.monotonic()
        r = run_wolfpack(cmd, "--run", "silent", "--connect", router, *extra, cwd=tmp_path)
        took = time.monotonic() - t0
        assert r.returncode == 1, r.stderr
        assert "no approximator service serves wolfpack/silent" in r.stderr, r.stderr
        assert "start `wolfpack approximator --run silent`" in r.stderr
        assert "within 5s" not in r.stderr and "within 300s" not in r.stderr, r.stderr
        print(f"\n{cmd}: {took:.1f} s: {r.stderr.strip()}")


def test_rerun_footer_warning_is_kept_out_of_the_output(tmp_path):
    """The viewer streams its recording without a footer on purpose (it adds one at the
    end): Rerun's warning about it is not printed (it was, in `make demo`)."""
    code = (
        "from viewer.sinks import quiet_rerun_file_sink\n"
        "quiet_rerun_file_sink()\n"
        "import rerun as rr\n"
        "rec = rr.RecordingStream('t', recording_id='t')\n"
        f"rec.set_sinks(rr.FileSink({str(tmp_path / 'x.rrd')!r}, write_footer=False))\n"
        "rec.log('p', rr.Points2D([[1, 2]]))\n"
        "rec.flush()\nrec.disconnect()\nprint('recorded')\n"
    )
    env = child_env()
    env.pop("RUST_LOG", None)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=120)  # fmt: skip
    assert r.returncode == 0 and "recorded" in r.stdout, r.stderr
    assert "write_footer" not in r.stderr and (tmp_path / "x.rrd").stat().st_size > 0, r.stderr


def test_a_free_port_is_not_taken_and_a_listening_one_is(procs):
    from bus.net import port_taken

    port = free_port()
    assert not port_taken(port)
    procs.start("router", "router", "--listen", f"tcp/127.0.0.1:{port}")
    wait_for_port(port)
    assert port_taken(port)


def test_the_whole_runs_figures_add_every_world_process():
    """Two world processes: ticks, seconds, resends and drops add up; the latency
    percentiles are those of every tick (to within the histogram's 1 % bins)."""
    from deploy.world_stats import whole_run

    first = {"ticks": 1000, "episodes": 10, "resends": 2, "duplicates": 1, "seconds": 2.0,
             "drops": {"act/stale-tick": 1}, "recoveries": []}  # fmt: skip
    lat1 = [0.0003] * 1000  # 300 us
    one = whole_run({**first, "tick_latency_us": {"p50": 300.0}}, lat1, None)
    assert one["processes"] == 1 and one["tick_latency_us"] == {"p50": 300.0}
    second = {
        "ticks": 3000,
        "episodes": 20,
        "resends": 0,
        "duplicates": 0,
        "seconds": 4.0,
        "drops": {"act/stale-tick": 2, "obs/range": 1},
        "recoveries": [{"cause": "x"}],
    }
    both = whole_run(second, [0.001] * 2970 + [0.01] * 30, one)  # fmt: skip
    assert both["processes"] == 2 and both["ticks"] == 4000 and both["episodes"] == 30
    assert both["seconds"] == 6.0 and both["ticks_per_second"] == round(4000 / 6, 1)
    assert both["resends"] == 2 and both["drops"] == {"act/stale-tick": 3, "obs/range": 1}
    assert both["recoveries"] == [{"cause": "x"}]
    lat = both["tick_latency_us"]  # 1000 ticks of 300 us, 2970 of 1 ms, 30 of 10 ms
    assert 990 <= lat["p50"] <= 1012 and 990 <= lat["p99"] <= 1012, lat
    assert 9900 <= lat["max"] <= 10120, lat
