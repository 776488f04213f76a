"""Rerun's web viewer, served by `wolfpack viewer --serve-web` on a real run, in a real
browser: Debian's Chromium (software WebGL) must draw the run, not a blank or loading page."""

from __future__ import annotations

import time

import pytest

from bus.net import free_port

from test_distributed import client_session
from test_viewer import wait_token
from webviewer import chromium, screenshot_when_drawn

pytestmark = pytest.mark.multiprocess


@pytest.mark.timeout(900)
def test_the_web_viewer_draws_a_real_run_in_chromium(tmp_path, procs, router):
    """Debian's Chromium draws with software WebGL, all on the CPU: beside other tests on two
    loaded cores (load 20) the run was drawn after 96 s at 960 x 600 and not within the old
    150 s at 1280 x 800 (the old size), so a small window and a budget of minutes, not
    seconds; on a quiet machine it draws in seconds and the test ends then."""
    chromium()  # a clear failure if the test set-up did not install it
    run = "browser"
    web, grpc = free_port(), free_port()
    viewer = procs.start(
        "viewer", "viewer", "--run", run, "--connect", router, "--serve-web", "--web-port",
        str(web), "--grpc-port", str(grpc), "--id", "web",
    )  # fmt: skip
    with client_session(router) as z:
        wait_token(z, f"wolfpack/{run}/alive/viewer/web")
    common = ["--run", run, "--runs-dir", str(tmp_path), "--connect", router]
    procs.start("world", "world", "--spec", "grid-paper-trace", "--episodes", "40", *common)
    for i in (0, 1):
        procs.start(f"agent-{i}", "agent", "--id", str(i), *common)
    t_run = time.monotonic()
    assert procs.wait("world", 120) == 0, procs.log("world")
    log = procs.log("viewer")
    url = next(w for w in log.split() if w.startswith(f"http://127.0.0.1:{web}/?url="))
    out = tmp_path / "web-viewer.png"
    t0 = time.monotonic()
    budget = 600
    counts, drawn_after = screenshot_when_drawn(url, out, timeout=budget, size=(960, 600))
    assert drawn_after < budget, (
        f"the web viewer did not draw the run in {time.monotonic() - t0:.0f}s: pixels of the "
        f"run's colours {counts} (screenshot {out})"
    )
    assert viewer.poll() is None  # still serving (it keeps serving after the run)
    print(f"\nrun {t0 - t_run:.1f} s, the browser drew it after {drawn_after:.1f} s")
