"""One writer per run directory: a lock file, ``<run>/.writer.lock``.

Whoever writes a run's directory holds it for as long as it runs: ``wolfpack up`` (and the
world it starts), a world started by hand, ``wolfpack train --local``.  The lock is an
``flock`` on the file, so the kernel releases it however its holder ends (``kill -9``
included); the file's text names the holder (pid, host, command, since when) for the error a
second writer gets.  A lock file whose holder is gone is stale: the next writer takes it over
and says so.  A supervisor passes its lock to the child that writes for it (the world under
``up``) as an open descriptor (:data:`LOCK_FD_ENV`): that child then holds the same lock,
which outlives the supervisor until the child ends too.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import socket
import sys
import time
from pathlib import Path

log = logging.getLogger("wolfpack.storage")

LOCK_NAME = ".writer.lock"
LOCK_FD_ENV = "WOLFPACK_RUN_LOCK_FD"
"""The descriptor of a lock its supervisor holds, in the environment of the child it gave it."""


class RunInUse(ValueError):
    """Another process writes this run directory (it is named)."""


class WriterLock:
    """The lock of run directory ``path`` (module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.dir = Path(path)
        self.path = self.dir / LOCK_NAME
        self.fd: int | None = None
        self.inherited = False
        self.stale: dict | None = None  # the holder found gone when the lock was taken
        self._made_dir = False  # acquire made the directory (release removes it if empty)

    # -- taking it -------------------------------------------------------------------------
    def acquire(self, command: str | None = None) -> WriterLock:
        """Hold the lock (creating the directory if needed), or RunInUse naming its holder.
        A lock handed down by a supervisor (:data:`LOCK_FD_ENV`) is taken as it is."""
        if self._inherit():
            return self
        self._made_dir = not self.dir.is_dir()
        self.dir.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read(fd)
                os.close(fd)
                raise RunInUse(
                    f"{self.dir} is being written by {describe(holder, held=True)}; one writer "
                    "at a time"
                ) from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # its holder removed the file as we opened it: take the new one
        previous = _read(fd)
        if previous:
            self.stale = previous
            log.warning("%s: taking over the lock of %s, which is gone", self.dir,
                        describe(previous))  # fmt: skip
        me = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": command or " ".join(sys.argv),
            "since": time.strftime("%Y-%m-%d %H:%M:%S %z"),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(me) + "\n").encode(), 0)
        self.fd = fd
        return self

    def _inherit(self) -> bool:
        value = os.environ.get(LOCK_FD_ENV)
        if not value or not value.isdigit():
            return False
        fd = int(value)
        try:
            mine = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            if mine:  # the same open file: succeeds only if that one holds it
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            mine = False
        if not mine:
            return False
        os.environ.pop(LOCK_FD_ENV)
        self.fd, self.inherited = fd, True
        return True

    def handed_down(self) -> dict[str, str]:
        """The environment that gives this lock to a child started with ``pass_fds=[fd]``."""
        assert self.fd is not None
        return {LOCK_FD_ENV: str(self.fd)}

    # -- letting go ------------------------------------------------------------------------
    def release(self) -> None:
        """Let go (the file goes too, unless the lock was handed down to this process: its
        supervisor removes it; and the directory, if taking the lock made it and nothing
        was written there)."""
        if self.fd is None:
            return
        if not self.inherited:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            if self._made_dir:
                with contextlib.suppress(OSError):
                    self.dir.rmdir()
        os.close(self.fd)
        self.fd = None

    def __enter__(self) -> WriterLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read(fd: int) -> dict:
    try:
        text = os.pread(fd, 4096, 0).decode()
        return json.loads(text) if text.strip() else {}
    except (OSError, ValueError):
        return {}


def describe(holder: dict, *, held: bool = False) -> str:
    """``pid 123 on host h (wolfpack up ...) since ...``, from a lock file's text; ``held``:
    the lock is held now (by that process, or by a child it handed it to)."""
    if not holder:
        return "another process (it has not said which yet)"
    pid, host = holder.get("pid"), holder.get("host")
    text = f"pid {pid} on {host} ({holder.get('command', '?')}) since {holder.get('since', '?')}"
    if held and host == socket.gethostname() and isinstance(pid, int) and not _alive(pid):
        text += " (that process is gone; a process it started still holds the lock)"
    return text


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
