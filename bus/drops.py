"""Count and log what a process drops, without letting a flood of bad input flood the log."""

from __future__ import annotations

import logging
import threading
from collections import Counter


class DropCounter:
    """Counts dropped messages by (what, reason).  The first ``loud`` drops of each kind are
    logged as warnings; after that one warning per ``every`` drops of that kind."""

    def __init__(self, log: logging.Logger, *, loud: int = 3, every: int = 1000) -> None:
        self._log = log
        self._loud = loud
        self._every = every
        self._counts: Counter[str] = Counter()
        self._lock = threading.Lock()

    def drop(self, what: str, reason: str, detail: object = "") -> None:
        key = f"{what}/{reason}"
        with self._lock:
            self._counts[key] += 1
            n = self._counts[key]
        if n <= self._loud or n % self._every == 0:
            more = f" (further drops of this kind are counted, logged every {self._every})"
            self._log.warning(
                "dropped %s: %s [%s #%d]%s", what, detail, key, n, more if n == self._loud else ""
            )

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._counts.items()))
