"""Helpers for tests that start real processes talking over Zenoh."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import settings

from bus.net import free_port, wait_for_port

# Property tests search the same examples on every run (CI included), so a failure is
# reproducible; HYPOTHESIS_PROFILE=explore searches new ones.
settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "deploy" / "specs" / "grid-paper.toml"


# -- the suite in parallel ---------------------------------------------------------------------
# `make test` runs `pytest -n auto --dist loadgroup` (pytest-xdist): one worker process per
# core, each test on whichever worker is free, so tests run side by side.  A test must not
# rely on the machine being quiet: ports from bus.net.free_port(), waits that poll for what
# they wait for (with a generous deadline), never a fixed sleep standing in for "long
# enough".  What cannot run beside another test gets a group: all tests of one
# xdist_group run on one worker, one after another (docs/dependencies.md#the-test-suite).
#
#   marker                     group         why
#   netns                      "netns"       namespaces of one name pattern and subnet, root
#   fixed_port                 "fixed-port"  a port that is not free_port()'s
#   @pytest.mark.xdist_group(name)           anything else that must not overlap with itself
#                                            (a shared file, one ROS_DOMAIN_ID for several)
#
# A new kind of shared resource: a marker in pyproject.toml's [tool.pytest.ini_options] and
# a line in GROUPS.  The longest tests are handed out first (LONGEST, then the other tests
# that start real processes, marker multiprocess, then the rest), so the run does not end
# with one long test on one worker while the other waits.
GROUPS = {"netns": "netns", "fixed_port": "fixed-port"}

LONGEST = (  # the slowest tests of a -n auto run (pytest --durations=40), slowest first
    "test_browser.py::test_the_web_viewer_draws_a_real_run_in_chromium",
    "test_viewer.py::test_late_stopped_killed_and_flooded_viewers_change_nothing",
    "test_security.py::test_a_secure_evaluation_gives_the_plain_runs_figures",
    "test_evaluation_bus.py::test_resume_of_a_run_stopped_during_its_evaluation_evaluates",
    "test_viewer.py::test_up_with_viewer_records_every_tick_and_writes_the_report",
    "test_approximator.py::test_wolfpack_eval_on_a_local_run",
    "test_approximator.py::test_mlp_fits_are_deterministic_bit_for_bit_across_processes",
    "test_arena.py::test_wolfpack_eval_runs_table_2s_tests_with_every_method",
    "test_approximator.py::test_a_state_has_the_same_actions_alone_and_in_any_batch",
    "test_study.py::test_a_study_stopped_with_ctrl_c_and_resumed",
    "test_faults.py::test_a_failing_disk_is_named_and_loses_nothing_earlier",
    "test_security.py::test_an_evaluation_whose_models_cannot_be_fitted_fails_the_run",
    "test_approximator_service.py::test_service_fits_after_the_agents_left_and_answers_a",
    "test_evaluation_bus.py::test_approximator_killed_during_the_evaluation_agents_use",
)


def _order(item) -> tuple[int, int]:
    name = item.nodeid.rpartition("/")[2]
    for rank, prefix in enumerate(LONGEST):
        if name.startswith(prefix):
            return 0, rank
    return (1 if item.get_closest_marker("multiprocess") is not None else 2), 0


def pytest_collection_modifyitems(config, items):
    for item in items:
        for marker, group in GROUPS.items():
            if item.get_closest_marker(marker) is not None:
                item.add_marker(pytest.mark.xdist_group(group))
    items.sort(key=_order)  # stable: within each kind, the files' own order


def wolfpack_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", *args]


def child_env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


def sigint_default() -> None:
    """``preexec_fn`` of a child the test will Ctrl-C: SIGINT back to its default, so that
    Python installs its KeyboardInterrupt handler even when the test run was started in the
    background of a non-interactive shell (which ignores SIGINT, and children inherit that;
    seen on a fresh clone whose suite was started with ``&``)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_wolfpack(*args: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        wolfpack_argv(*args), cwd=cwd, capture_output=True, text=True, timeout=timeout,
        env=child_env(),
    )  # fmt: skip


class Procs:
    """Background processes of one test; every one is stopped at the end, whatever happens."""

    def __init__(self, cwd: Path) -> None:
        self.cwd = cwd
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, *args: str, argv: list[str] | None = None) -> subprocess.Popen:
        log = open(self.cwd / f"{name}.log", "w")  # noqa: SIM115 (closed with the process)
        p = subprocess.Popen(
            argv or wolfpack_argv(*args), cwd=self.cwd, stdout=log, stderr=subprocess.STDOUT,
            env=child_env(), start_new_session=True,
        )  # fmt: skip
        self.procs.append((name, p))
        return p

    def log(self, name: str) -> str:
        return (self.cwd / f"{name}.log").read_text()

    def wait(self, name: str, timeout: float) -> int:
        p = dict(self.procs)[name]
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{name} did not exit within {timeout}s:\n{self.log(name)}"
            ) from None

    def stop_all(self) -> None:
        for _, p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for _, p in self.procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    yield p
    p.stop_all()


@pytest.fixture
def router(procs):
    """A real `wolfpack router` on a free port; yields its endpoint."""
    port = free_port()
    procs.start("router", "router", "--listen", f"tcp/127.0.0.1:{port}")
    wait_for_port(port)
    return f"tcp/127.0.0.1:{port}"
