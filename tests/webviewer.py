"""Rerun's web viewer in a real browser: Debian's Chromium driven by Playwright (the system
binary; never ``playwright install``), software WebGL.  Used by the browser test and by
``bench/viewer_screenshot.py`` (the README's screenshot)."""

from __future__ import annotations

import io
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from viewer.worlds.common import AGENT_COLORS
from viewer.worlds.grid import HOME_CELL, OBSTACLE_CELL

# What only a drawn run puts on the screen: the home row, obstacles, agents and their paths.
RUN_COLOURS = {
    "home row": HOME_CELL,
    "obstacle": OBSTACLE_CELL,
    "agent 0": AGENT_COLORS[0],
    "agent 1": AGENT_COLORS[1],
}


def chromium() -> str:
    exe = shutil.which("chromium")
    if exe is None:
        raise AssertionError(
            "Debian's chromium is not installed: `make test` installs it (apt-get install "
            "chromium, as root)"
        )
    return exe


def colour_counts(png: bytes, tolerance: int = 14) -> dict[str, int]:
    """Pixels of the screenshot close to each of RUN_COLOURS."""
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    return {
        name: int((np.abs(img - np.array(rgb, dtype=np.int16)).max(axis=2) <= tolerance).sum())
        for name, rgb in RUN_COLOURS.items()
    }


def shows_the_run(counts: dict[str, int], at_least: int = 150) -> bool:
    return all(n >= at_least for n in counts.values())


def screenshot_when_drawn(
    url: str,
    out: Path,
    *,
    timeout: float = 120.0,
    settle: float = 0.0,
    size: tuple[int, int] = (1280, 800),
) -> tuple[dict[str, int], float]:
    """Open ``url`` in headless Chromium, screenshot it every few seconds until the run is
    drawn (:func:`shows_the_run`) or ``timeout`` passes, wait ``settle`` more seconds, save
    the last screenshot to ``out``.  Returns (colour counts, seconds until drawn)."""
    from playwright.sync_api import sync_playwright

    home = tempfile.mkdtemp(prefix="wolfpack-chromium-")
    t0 = time.monotonic()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=chromium(),
                args=["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"],
                env={**os.environ, "HOME": home},
            )
            try:
                page = browser.new_page(viewport={"width": size[0], "height": size[1]})
                page.goto(url, timeout=120_000)
                counts: dict[str, int] = {}
                drawn_at = None
                while time.monotonic() - t0 < timeout:
                    page.wait_for_timeout(2500)
                    # a frame of software WebGL on a loaded machine can take a minute: the
                    # budget left, not a fixed timeout
                    left = max(30.0, timeout - (time.monotonic() - t0))
                    png = page.screenshot(timeout=left * 1000)
                    counts = colour_counts(png)
                    if shows_the_run(counts):
                        drawn_at = time.monotonic() - t0
                        break
                if drawn_at is not None and settle > 0:
                    page.wait_for_timeout(settle * 1000)
                    png = page.screenshot(timeout=90_000)
                out.write_bytes(png)
                return counts, drawn_at if drawn_at is not None else float("inf")
            finally:
                browser.close()
    finally:
        shutil.rmtree(home, ignore_errors=True)
