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
# a line in GROUPS.  The tests that start real processes (marker multiprocess, the long ones)
# are handed out first, so the run does not end with one long test on one worker while the
# other waits.
GROUPS = {"netns": "netns", "fixed_port": "fixed-port"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        for marker, group in GROUPS.items():
            if item.get_closest_marker(marker) is not None:
                item.add_marker(pytest.mark.xdist_group(group))
    # stable: within each kind, the files' own order
    items.sort(key=lambda item: item.get_closest_marker("multiprocess") is None)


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
