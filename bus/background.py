"""Work a process shell must do but must not do on a tick: disk writes, in order, on a thread.

A snapshot or checkpoint file is written with fsync (``storage.rundir.atomic_write``), which
takes 3-90 ms on this kind of machine; done inside the callback that answers a tick, it
holds up every process of the run.  :class:`Background` runs such jobs one after another on
a thread of its own; the shell learns when each is done (its callback) and reports it (an
agent's ``act`` carries ``saved``, see ``bus.messages.Act``).  The first job that raises
stops the worker: :attr:`error` keeps the exception and ``on_error`` is called, so the
process can fail loudly, naming what it could not write.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable


class Background:
    """A worker thread running submitted jobs in order."""

    def __init__(self, name: str, on_error: Callable[[BaseException], None] | None = None):
        self.error: BaseException | None = None
        self._on_error = on_error
        self._jobs: deque = deque()
        self._busy = False
        self._closed = False
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable, *args) -> None:
        """Queue ``fn(*args)``; raises the worker's error if an earlier job failed."""
        with self._cv:
            if self.error is not None:
                raise self.error
            if self._closed:
                raise RuntimeError("the background worker is closed")
            self._jobs.append((fn, args))
            self._cv.notify_all()

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every queued job ran (or one failed); False if ``timeout`` passed."""
        with self._cv:
            return self._cv.wait_for(
                lambda: self.error is not None or not (self._jobs or self._busy), timeout
            )

    def close(self, timeout: float | None = None) -> None:
        """Run what is queued, then stop the thread; raises the worker's error if any."""
        self.flush(timeout)
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout)
        if self.error is not None:
            raise self.error

    def _work(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._jobs or self._closed)
                if not self._jobs:
                    return
                fn, args = self._jobs.popleft()
                self._busy = True
            try:
                fn(*args)
            except BaseException as exc:  # kept and re-raised by the owner
                with self._cv:
                    self.error = exc
                    self._busy = False
                    self._jobs.clear()
                    self._cv.notify_all()
                if self._on_error is not None:
                    self._on_error(exc)
                return
            with self._cv:
                self._busy = False
                self._cv.notify_all()
