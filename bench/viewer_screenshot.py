"""The README's screenshot of Rerun's web viewer on a real run, taken in a real browser.

Run from the project root, in the project's virtualenv (needs Debian's chromium)::

    python bench/viewer_screenshot.py                  # writes docs/viewer.png

A router, the world, two agents and ``wolfpack viewer --serve-web`` (attached before the
first tick) run ``grid-paper-trace`` for 150 episodes; once the run is over, headless
Chromium (software WebGL, driven by Playwright with the system browser) opens the viewer's
URL, waits until the run is drawn and a few seconds more, and the page is saved.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from viewer_overhead import wait_token, wolfpack  # noqa: E402

from bus.net import free_port, wait_for_port  # noqa: E402

from webviewer import screenshot_when_drawn  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=150)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "viewer.png")
    ap.add_argument("--settle", type=float, default=8.0, help="seconds after it is drawn")
    args = ap.parse_args()
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    port, web, grpc = free_port(), free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = "viewer-screenshot"
    procs = []
    with tempfile.TemporaryDirectory(prefix="wolfpack-shot-") as tmp:
        common = ["--run", run, "--runs-dir", tmp, "--connect", endpoint]
        log = Path(tmp) / "viewer.log"
        try:
            procs.append(
                subprocess.Popen(
                    wolfpack("router", "--listen", endpoint),
                    env=env,
                    cwd=ROOT,
                    stdout=subprocess.DEVNULL,
                )
            )
            wait_for_port(port, timeout=20)
            with log.open("w") as f:
                procs.append(
                    subprocess.Popen(
                        wolfpack(
                            "viewer",
                            *common,
                            "--id",
                            "0",
                            "--serve-web",
                            "--web-port",
                            str(web),
                            "--grpc-port",
                            str(grpc),
                        ),
                        env=env,
                        cwd=ROOT,
                        stdout=f,
                        stderr=subprocess.STDOUT,
                    )
                )
            wait_token(endpoint, f"wolfpack/{run}/alive/viewer/0")
            spec = "grid-paper-trace"
            world = subprocess.Popen(
                wolfpack("world", "--spec", spec, "--episodes", str(args.episodes), *common),
                env=env,
                cwd=ROOT,
                stdout=subprocess.DEVNULL,
            )
            procs.append(world)
            for i in (0, 1):
                procs.append(
                    subprocess.Popen(
                        wolfpack("agent", "--id", str(i), *common),
                        env=env,
                        cwd=ROOT,
                        stdout=subprocess.DEVNULL,
                    )
                )
            world.wait()
            time.sleep(2)
            url = next(w for w in log.read_text().split() if w.startswith("http://127.0.0.1:"))
            counts, drawn = screenshot_when_drawn(
                url, args.out, timeout=240, settle=args.settle, size=(1600, 1000)
            )
            print(f"drawn after {drawn:.0f} s; colour pixels {counts}; saved {args.out}")
        finally:
            for p in reversed(procs):
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                p.wait(20)
    return 0


if __name__ == "__main__":
    sys.exit(main())
