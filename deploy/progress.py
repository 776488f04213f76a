"""The training progress of ``train --local`` and ``up``: episode, return, steps, success rate
over the last 20 episodes, environment steps per second.

On a terminal it is a tqdm bar that the children's log lines are printed above.  When stderr
is not a terminal (a pipe, a file, CI) a bar would be redrawn into the captured log before
every log line, so it is a plain line instead, written at most every :data:`PLAIN_EVERY`
seconds and once at the end, and a log line is only printed."""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TextIO

PLAIN_EVERY = 5.0
"""Seconds between two plain progress lines (stderr not a terminal)."""


class TrainingProgress:
    """``file``: where the progress goes (stderr); ``clock``: seconds, for the plain lines'
    interval (given by tests)."""

    def __init__(
        self,
        total: int,
        desc: str,
        *,
        file: TextIO | None = None,
        every: float = PLAIN_EVERY,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total, self.desc = total, desc
        self._file = file if file is not None else sys.stderr
        self._every, self._clock = every, clock
        self._recent: deque[bool] = deque(maxlen=20)
        self._steps = 0
        self._done = 0
        self._last: tuple[float, int] = (0.0, 0)  # (sum of returns, steps) of the last episode
        self._t0 = time.perf_counter()
        self._bar = None
        if _is_terminal(self._file):
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit="ep", desc=desc, dynamic_ncols=True,
                             file=self._file)  # fmt: skip
        self._line_at = clock()
        self._line_done = 0  # episodes done at the last plain line

    @property
    def plain(self) -> bool:
        """Whether progress is written as plain lines (stderr not a terminal)."""
        return self._bar is None

    def episode(self, steps: int, returns: Sequence[float], delivered: bool) -> None:
        self._recent.append(delivered)
        self._steps += steps
        self._done += 1
        self._last = (sum(returns), steps)
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(ret=f"{self._last[0]:.0f}", steps=steps,
                                  success=self._success(), sps=self._sps(),
                                  refresh=False)  # fmt: skip
        elif self._clock() - self._line_at >= self._every:
            self._line()

    def _success(self) -> str:
        return f"{sum(self._recent) / len(self._recent):.0%}"

    def _sps(self) -> str:
        dt = time.perf_counter() - self._t0
        return f"{self._steps / dt:,.0f}" if dt > 0 else "-"

    def _line(self) -> None:
        ret, steps = self._last
        pct = f"{self._done / self.total:.0%}" if self.total else "-"
        print(
            f"{self.desc}: {self._done}/{self.total} ep ({pct}), ret {ret:.0f}, steps {steps}, "
            f"success {self._success()}, {self._sps()} steps/s",
            file=self._file,
            flush=True,
        )
        self._line_at, self._line_done = self._clock(), self._done

    def write(self, line: str) -> None:
        """Print a line (above the bar, on a terminal)."""
        if self._bar is not None:
            self._bar.write(line)
        else:
            print(line, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self._done > self._line_done:
            self._line()  # where it ended


def _is_terminal(file: TextIO) -> bool:
    try:
        return file.isatty()
    except (AttributeError, ValueError):  # no isatty, or closed
        return False
