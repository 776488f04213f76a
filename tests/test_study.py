"""``wolfpack study``: study files checked before any run (errors naming the line), runs equal
to ``wolfpack train --local``, worker processes and Dask giving the same table, a study
stopped with Ctrl-C and resumed giving the table of one run through, and the statistics
against their definitions.  Tiny studies only (2 cells x 2 seeds, a few episodes): long
studies are docs/studies.md's."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

from deploy.local import train_local
from deploy.spec import load_spec
from study import stats
from study.design import StudyError, key_lines, load_study
from study.engine import jobs_of, run_study
from study.report import write_outputs
from study.run import run_job

from conftest import sigint_default

ROOT = Path(__file__).resolve().parents[1]

TINY = """\
[study]
name = "tiny"
specs = ["grid-paper-trace"]
seeds = [0, 1]
episodes = {episodes}

[set]
world.max_steps = 60          # short failures: the tests stay fast

[sweep]
learner.trace_lambda = [0.0, 0.5]

[first_phase]
every = 1

[second_phase]
sets = ["bottom-row"]
methods = ["qtable", "kernel"]
policies = ["greedy", "sample"]

[compare]
baseline = "learner.trace_lambda=0.5"
"""

TIMING = ("wall_seconds", "cpu_seconds")


def _write(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _table(path: Path) -> list[dict]:
    """results.csv without its timing columns (the only ones that differ between runs)."""
    with open(path) as f:
        return [{k: v for k, v in r.items() if not k.endswith(TIMING)} for r in csv.DictReader(f)]


def _group(pgid: int) -> list[str]:
    """The processes left in a process group (pgrep)."""
    found = subprocess.run(["pgrep", "-g", str(pgid)], capture_output=True, text=True)
    return found.stdout.split()


def _untimed(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if not k.endswith(TIMING)} for r in rows]


def _cli(*args, cwd: Path, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH":
                          str(ROOT)}, timeout=300, **kw)  # fmt: skip


# -- the study file ------------------------------------------------------------------------------
def test_a_study_file_gives_its_cells_and_runs(tmp_path):
    study = load_study(_write(tmp_path, TINY.format(episodes=3)))
    assert [c.label for c in study.cells] == [
        "learner.trace_lambda=0.0",
        "learner.trace_lambda=0.5",
    ]
    assert study.swept == ("learner.trace_lambda",)
    assert len(study.runs()) == 4 and study.seeds == (0, 1)
    text = study.cells[1].spec_text
    assert "trace_lambda = 0.5" in text and "max_steps = 60" in text
    assert study.cell("learner.trace_lambda=0.5").id == study.cells[1].id


def test_key_lines_finds_dotted_and_quoted_keys_and_tables():
    text = '[study]\nname = "x"\n\n[sweep]\n"learner.kind" = [1]\nlearner.alpha = [\n  0.1,\n]\n'
    lines = key_lines(text)
    assert lines == {"study": 1, "study.name": 2, "sweep": 4, "sweep.learner.kind": 5,
                     "sweep.learner.alpha": 6}  # fmt: skip


BAD = [
    # (what to change in TINY, words the error says); it names the changed line
    (("[first_phase]\nevery = 1", "[first_phase]\nevery = 1\nevry = 2"), "unknown key 'evry'"),
    (("learner.trace_lambda = [0.0, 0.5]", "learner.trace_lambda = []"), "is empty"),
    (("seeds = [0, 1]", 'seeds = [0, "1"]'), "must be ints"),
    (("seeds = [0, 1]", "seeds = [0, 1.5]"), "must be ints"),
    (("learner.trace_lambda = [0.0, 0.5]", "learner.tracelambda = [0.0, 0.5]"), "tracelambda"),
    (("world.max_steps = 60", "wrld.max_steps = 60"), "has no [wrld] table"),
    (
        ("learner.trace_lambda = [0.0, 0.5]", "learner.trace_lambda = [0.0, 7]"),
        "trace_lambda must be in [0, 1]",
    ),
    (("[compare]", "[compair]"), "unknown table [compair]"),
    (
        ('baseline = "learner.trace_lambda=0.5"', 'baseline = "learner.trace_lambda=0.7"'),
        "names 0 cells",
    ),
    (('sets = ["bottom-row"]', 'sets = ["tests"]'), "no start set 'tests'"),
    (('policies = ["greedy", "sample"]', 'policies = ["greedy", "softmax"]'), "softmax"),
]


@pytest.mark.parametrize(("change", "says"), BAD)
def test_a_bad_study_file_is_one_error_naming_its_line(tmp_path, change, says):
    text = TINY.format(episodes=3).replace(*change)
    assert text != TINY.format(episodes=3)
    changed = change[1].splitlines()[-1]
    line = next(n for n, t in enumerate(text.splitlines(), 1) if t.startswith(changed))
    path = _write(tmp_path, text)
    with pytest.raises(StudyError) as err:
        load_study(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}:{line}: "), msg
    assert says in msg, msg


def test_a_bad_study_file_stops_the_command_before_any_run(tmp_path):
    path = _write(tmp_path, TINY.format(episodes=3).replace("seeds = [0, 1]", "seeds = [0, true]"))
    out = tmp_path / "out"
    proc = _cli("study", path, "--out", out, cwd=tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines == [f"wolfpack: error: {path}:4: study.seeds must be ints: True is not"]
    assert not out.exists()


# -- runs ----------------------------------------------------------------------------------------
def test_a_run_trains_as_train_local_and_measures_its_checks(tmp_path):
    study = load_study(_write(tmp_path, TINY.format(episodes=8)))
    job = jobs_of(study)[3]  # trace 0.5, seed 1
    result = run_job(job)
    first = result["rows"][0]
    spec = load_spec(_write(tmp_path, job["spec_text"], "spec.toml"))
    local = train_local(spec.with_overrides(seed=1, episodes=8)).report
    conv = local["convergence"]
    assert first["first_delivery"] == conv["episodes_to_first_greedy_delivery"]
    assert first["stable_from"] == conv["episodes_to_stable_greedy"]
    assert first["training_deliveries"] == local["training"]["deliveries"]
    assert first["final_delivered"] == int(local["greedy"]["delivered"])
    assert first["optimum"] == local["greedy"]["optimal_steps"] == 11
    assert len(result["curve"]) == 8
    second = result["rows"][1:]
    assert [(r["method"], r["policy"]) for r in second] == [
        ("qtable", "greedy"),
        ("qtable", "sample"),
        ("kernel", "greedy"),
        ("kernel", "sample"),
    ]
    assert all(r["starts"] == 56 and 0 <= r["delivered"] <= 56 for r in second)
    assert all(r["within_2x"] <= r["delivered"] for r in second)
    assert _untimed(run_job(job)["rows"]) == _untimed(result["rows"])  # a function of its job


def test_processes_and_dask_give_the_same_table(tmp_path):
    import dask.distributed  # noqa: F401  the study extra, installed by make: a failure, not a skip

    study = load_study(_write(tmp_path, TINY.format(episodes=3)))
    a, info_a = run_study(study, tmp_path / "a", jobs=2, progress=False)
    b, info_b = run_study(study, tmp_path / "b", jobs=2, engine="dask", progress=False)
    assert info_a["ran"] == info_b["ran"] == 4
    for d, res, info in ((tmp_path / "a", a, info_a), (tmp_path / "b", b, info_b)):
        write_outputs(study, res, d, info)
    assert _table(tmp_path / "a" / "results.csv") == _table(tmp_path / "b" / "results.csv")
    assert (tmp_path / "a" / "aggregates.csv").read_text() == (
        tmp_path / "b" / "aggregates.csv").read_text()  # fmt: skip
    md = (tmp_path / "a" / "study.md").read_text()
    assert "## Probability of improvement" in md and "IQM" in md
    for png in ("aggregates", "profiles", "curves", "improvement"):
        assert (tmp_path / "a" / f"{png}.png").stat().st_size > 5000


def test_a_study_stopped_with_ctrl_c_and_resumed_gives_the_table_of_one_run_through(tmp_path):
    text = TINY.format(episodes=60).replace("seeds = [0, 1]", "seeds = [0, 1, 2, 3]")
    text = text.replace('methods = ["qtable", "kernel"]', 'methods = ["qtable"]')
    path = _write(tmp_path, text)
    study = load_study(path)
    whole, part = tmp_path / "whole", tmp_path / "part"
    results, info = run_study(study, whole, jobs=2, progress=False)
    write_outputs(study, results, whole, info)
    # the same study, stopped by Ctrl-C (SIGINT to its process group, as a terminal sends it)
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "study", str(path), "--out",
                             str(part), "--no-progress"], cwd=tmp_path, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)},
                            preexec_fn=sigint_default)  # fmt: skip
    deadline = time.monotonic() + 240
    while not list(part.glob("runs/*/seed-*.json")) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    kept = list(part.glob("runs/*/seed-*.json"))
    assert 1 <= len(kept) < 8, "interrupted after the first result, before the last"
    assert "--resume runs the rest" in err
    assert not list(part.glob("runs/*/.*.tmp")), "a result file is whole or absent"
    deadline = time.monotonic() + 30  # its helpers (spawn's resource tracker) end after it
    while _group(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _group(proc.pid) == [], "the study's workers ended with it"
    with pytest.raises(StudyError, match="--resume keeps the finished ones"):
        run_study(study, part, progress=False)  # nothing is overwritten without --resume
    results, info = run_study(study, part, jobs=2, resume=True, progress=False)
    assert (info["ran"], info["kept"]) == (8 - len(kept), len(kept))
    write_outputs(study, results, part, info)
    assert _table(part / "results.csv") == _table(whole / "results.csv")
    assert (part / "aggregates.csv").read_text() == (whole / "aggregates.csv").read_text()


# -- statistics ----------------------------------------------------------------------------------
def test_the_iqm_is_the_mean_of_the_middle_half_and_its_interval_holds_it():
    x = np.array([9.0, 1, 2, 3, 4, 5, 6, 100])
    assert stats.iqm(x) == pytest.approx(np.mean(np.sort(x)[2:6]))
    est = stats.aggregate(np.random.default_rng(3).normal(1.0, 1.0, 40))
    for e in est.values():
        assert e.lo <= e.value <= e.hi
    assert est["iqm"].hi - est["iqm"].lo < 1.5
    assert stats.estimate(np.full(5, 2.0)) == stats.Estimate(2.0, 2.0, 2.0)
    # stratified: each task's runs resampled apart, so a task's spread cannot leak into another
    tasks = [np.zeros(10), np.full(10, 10.0)]
    e = stats.estimate(tasks, "mean")
    assert e.value == e.lo == e.hi == 5.0


def test_probability_of_improvement_is_the_mann_whitney_statistic_over_pairs():
    rng = np.random.default_rng(5)
    x, y = rng.normal(1.0, 1.0, 15), rng.normal(0.0, 1.0, 12)
    u = sps.mannwhitneyu(x, y).statistic
    p = stats.probability_of_improvement(x, y)
    assert p.value == pytest.approx(u / (len(x) * len(y)))
    assert p.lo <= p.value <= p.hi
    assert stats.probability_of_improvement(y + 100, y).value == 1.0
    assert stats.probability_of_improvement(y, y).value == 0.5
    two = stats.probability_of_improvement([x, y], [y, y])
    assert two.value == pytest.approx((u / (len(x) * len(y)) + 0.5) / 2)


def test_the_package_imports_no_zenoh():
    code = ("import sys; import study.design, study.engine, study.run, study.report, "
            "study.stats; assert not any(m == 'zenoh' or m.startswith('zenoh.') "
            "for m in sys.modules), sorted(m for m in sys.modules if 'zenoh' in m)")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_the_grid_studys_q_and_hysteretic_cells_differ_only_by_beta(tmp_path):
    """studies/grid-learners.toml's `q` and `hysteretic` give the same figures (docs/studies.md
    says why: on that task every negative TD error is a small discount drift); this holds
    that it is not the override: the hysteretic cell keeps its beta (0.01) and the shared
    keys of Table 1, and its learner moves by beta on a negative TD error where `q` moves by
    alpha."""
    from learner.registry import build_learner

    study = load_study(ROOT / "studies" / "grid-learners.toml")
    specs = {}
    for kind in ("q", "hysteretic"):
        p = tmp_path / f"{kind}.toml"
        p.write_text(study.cell(f"learner.kind={kind}").spec_text)
        specs[kind] = load_spec(p).learner
    q, h = specs["q"], specs["hysteretic"]
    assert type(h).__name__ == "HystereticConfig" and h.beta == 0.01
    shared = ("alpha", "gamma", "epsilon", "epsilon_decay", "epsilon_min", "trace_lambda")
    assert [getattr(q, k) for k in shared] == [getattr(h, k) for k in shared]
    assert [getattr(q, k) for k in shared] == [0.1, 0.98, 0.7, 0.5, 0.0, 0.5]
    moved = {}
    for kind, config in specs.items():
        learner = build_learner(4, config, seed=0)
        learner.update(0, 1, 1.0, 1, True)  # Q(0, 1): 0 -> alpha * 1 = 0.1 (delta >= 0)
        learner.update(0, 1, 0.0, 1, True)  # delta = -0.1: alpha for q, beta for hysteretic
        moved[kind] = learner.q_values(0)[1]
    assert moved["q"] == pytest.approx(0.1 - 0.1 * 0.1)
    assert moved["hysteretic"] == pytest.approx(0.1 - 0.01 * 0.1)
