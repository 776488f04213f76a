"""The episode history a world keeps for observers that attach mid-run (``world/history``).

It holds the ``episode`` messages exactly as they were published, so answering a query costs
no re-encoding.  It answers for the last ``limit`` episodes; older ones are forgotten (in
chunks, so at most 1.25 x ``limit`` messages are ever held) and ``retained_from`` says where
the history now starts.  An ``episode`` message of a two-agent run is about 90 bytes, so the
default bound of 50,000 episodes costs at most about 8 MiB (measured with tracemalloc: 6.4 MiB
at 62,500 appended, 8.1 MiB peak).  No I/O, no Zenoh: the world server wraps it.
"""

from __future__ import annotations

import threading

DEFAULT_LIMIT = 50_000


class EpisodeHistory:
    """The last ``limit`` encoded episode summaries of a run, numbered from 0."""

    def __init__(self, limit: int = DEFAULT_LIMIT) -> None:
        if limit < 1:
            raise ValueError(f"the history must hold at least one episode, got {limit}")
        self.limit = limit
        self._records: list[bytes] = []
        self._start = 0  # episode number of self._records[0]
        self._lock = threading.Lock()

    @property
    def finished(self) -> int:
        """Episodes appended so far (forgotten ones included)."""
        with self._lock:
            return self._start + len(self._records)

    @property
    def retained_from(self) -> int:
        with self._lock:
            return self._start

    def append(self, episode: int, payload: bytes) -> None:
        """Record the message of episode ``episode``, which must be the next one."""
        with self._lock:
            expected = self._start + len(self._records)
            if episode != expected:
                raise ValueError(f"episode {episode} appended, expected {expected}")
            self._records.append(payload)
            # forget in chunks of a quarter of the bound: amortised O(1) per episode
            excess = len(self._records) - self.limit
            if excess > 0 and (excess >= self.limit // 4 or self.limit < 4):
                del self._records[:excess]
                self._start += excess

    def truncate(self, episodes: int) -> None:
        """Keep the first ``episodes`` episodes only (a rollback to a checkpoint): the next
        append is episode ``episodes``.  A world that resumes at a checkpoint it has no
        history for starts its history there."""
        with self._lock:
            keep = episodes - self._start
            if 0 <= keep <= len(self._records):
                del self._records[keep:]
            else:
                self._records = []
                self._start = episodes

    def page(self, since: int, size: int) -> tuple[int, list[bytes], int, int]:
        """(first, records, retained_from, finished): up to ``size`` records from episode
        ``since`` on, or from the oldest still held if ``since`` was forgotten."""
        with self._lock:
            start = self._start
            held = len(self._records)
            overflow = max(0, held - self.limit)  # not yet trimmed: already forgotten
            oldest = start + overflow
            first = min(max(since, oldest), start + held)
            lo = first - start
            return first, self._records[lo : lo + size], oldest, start + held
