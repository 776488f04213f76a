"""The training progress bar of ``train --local`` and ``up``: episode, return, steps, success
rate over the last 20 episodes, environment steps per second."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence


class TrainingProgress:
    def __init__(self, total: int, desc: str) -> None:
        from tqdm import tqdm

        self._bar = tqdm(total=total, unit="ep", desc=desc, dynamic_ncols=True)
        self._recent: deque[bool] = deque(maxlen=20)
        self._steps = 0
        self._t0 = time.perf_counter()

    def episode(self, steps: int, returns: Sequence[float], delivered: bool) -> None:
        self._recent.append(delivered)
        self._steps += steps
        dt = time.perf_counter() - self._t0
        self._bar.update(1)
        self._bar.set_postfix(
            ret=f"{sum(returns):.0f}",
            steps=steps,
            success=f"{sum(self._recent) / len(self._recent):.0%}",
            sps=f"{self._steps / dt:,.0f}" if dt > 0 else "-",
            refresh=False,
        )

    def write(self, line: str) -> None:
        """Print a line above the bar."""
        self._bar.write(line)

    def close(self) -> None:
        self._bar.close()
