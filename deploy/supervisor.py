"""The children of ``wolfpack up``: started, their output streamed with a ``[name]`` prefix,
restarted when they crash, stopped at the end.

Every child is told who its supervisor is (:data:`deploy.lifeline.PARENT_ENV`) and ends
when the supervisor ends, however it ends (:func:`deploy.lifeline.follow_parent`): no
process of a run outlives its ``up``.  Children are started from one thread only (the
supervisor's), since the kernel's parent-death signal follows the thread that started a
child.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from bus.net import listens, wait_for_port
from deploy.lifeline import PARENT_ENV


class ChildFailed(RuntimeError):
    """A child of ``up`` failed for good (named, with its last lines where it has some)."""


@dataclass
class Child:
    name: str
    argv: list[str]
    pass_fds: tuple[int, ...] = ()
    env: dict[str, str] = field(default_factory=dict)  # on top of up's own environment
    proc: subprocess.Popen | None = None
    tail: deque = field(default_factory=lambda: deque(maxlen=30))
    reader: threading.Thread | None = None
    restarts: int = 0

    @property
    def returncode(self) -> int | None:
        return self.proc.poll() if self.proc is not None else None


def child_argv(role: str, *args: str, log_level: str) -> list[str]:
    """The command line of a child: the same ``wolfpack`` command a user would type."""
    return [sys.executable, "-m", "deploy.cli", "--log-level", log_level, role, *args]


class Supervisor:
    """Child processes with prefixed log streaming, restarts and clean shutdown."""

    def __init__(self, write: Callable[[str], None] = print) -> None:
        self.children: list[Child] = []
        self._write = write
        self._lock = threading.Lock()

    def start(
        self,
        name: str,
        argv: list[str],
        *,
        pass_fds: Sequence[int] = (),
        env: dict[str, str] | None = None,
    ) -> Child:
        child = Child(name, argv, tuple(pass_fds), dict(env or {}))
        self._spawn(child)
        self.children.append(child)
        return child

    def restart(self, child: Child, argv: list[str]) -> None:
        """Start ``child`` again (it has exited), with ``argv``."""
        if child.reader is not None:
            child.reader.join(timeout=2.0)
        child.argv = argv
        child.restarts += 1
        self._spawn(child)

    def _spawn(self, child: Child) -> None:
        env = {**os.environ, **child.env, "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid())}
        child.proc = subprocess.Popen(
            child.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            env=env,
            pass_fds=child.pass_fds,
        )
        child.reader = threading.Thread(target=self._pump, args=(child,), daemon=True)
        child.reader.start()

    def _pump(self, child: Child) -> None:
        assert child.proc is not None and child.proc.stdout is not None
        for line in child.proc.stdout:
            line = line.rstrip("\n")
            child.tail.append(line)
            with self._lock:
                self._write(f"[{child.name}] {line}")

    def failed(self, names: set[str] | None = None) -> Child | None:
        """A child (of ``names``) that exited with a non-zero code, if any."""
        for c in self.children:
            if names is not None and c.name not in names:
                continue
            rc = c.returncode
            if rc is not None and rc != 0:
                return c
        return None

    def all_exited(self, names: set[str]) -> bool:
        return all(c.returncode is not None for c in self.children if c.name in names)

    def stop_one(self, name: str, timeout: float) -> int | None:
        """SIGTERM child ``name`` and wait for it (SIGKILL after ``timeout``); its code."""
        for c in self.children:
            if c.name != name or c.proc is None:
                continue
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
                try:
                    c.proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    self._write(f"[{c.name}] did not stop in {timeout:.0f}s; killing it")
                    c.proc.kill()
                    c.proc.wait()
            return c.proc.returncode
        return None

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM every live child, SIGKILL what is still alive after ``timeout``."""
        live = [c for c in self.children if c.proc and c.proc.poll() is None]
        for c in live:
            c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for c in live:
            try:
                c.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._write(f"[{c.name}] did not stop in {timeout}s; killing it")
                c.proc.kill()
                c.proc.wait()
        for c in self.children:
            if c.reader is not None:
                c.reader.join(timeout=2.0)


def wait_until_listening(child: Child, endpoint: str, timeout: float) -> None:
    """Until ``child`` itself listens on ``endpoint`` (``PROTO/HOST:PORT``): ChildFailed if
    it exits first, if nothing listens there after ``timeout``, or if what listens there is
    another process (``up`` never uses a router it did not start)."""
    _, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    try:
        wait_for_port(int(port), host=host.strip("[]"), timeout=timeout,
                      exited=lambda: child.returncode)  # fmt: skip
    except ChildProcessError:
        raise ChildFailed(
            f"{child.name} exited with code {child.returncode}; its last lines:\n"
            + "\n".join(f"  {line}" for line in child.tail)
        ) from None
    except TimeoutError:
        raise ChildFailed(f"{child.name} is not listening on {endpoint} after {timeout}s") from None
    if listens(child.proc.pid, int(port)) is False:
        # another process answered while ours was failing to bind: never run on it
        raise ChildFailed(f"{endpoint} is held by another process, not by this run's {child.name}")


@dataclass
class Restarts:
    """The supervision rules of a run (``[supervision]`` of its spec, ``over()``: training's
    last episode is over) applied to a child that exited with a non-zero code."""

    limit: int
    backoff: float
    write: Callable[[str], None]
    over: Callable[[], bool] = lambda: False
    left: dict[str, int] = field(default_factory=dict)  # agents that left after training

    def handle(self, sup: Supervisor, child: Child) -> None:
        """Restart a crashed child (the world resumes from its newest checkpoint and rolls
        the agents back to it; a restarted agent rejoins and the world rolls back), at most
        ``limit`` times each, after ``backoff`` seconds doubled each time; ChildFailed past
        that, or for a code a restart cannot help (2: bad input; 3: the world's evaluation
        failed, see ``deploy.nodes``).

        Not an agent that exits once training is over (``over()``): its final snapshot is
        on disk, and a new process cannot take up the evaluation in its place (the world
        ends the evaluation with an error when an agent leaves it); it is recorded in
        ``left``."""
        code = child.returncode
        if child.name.startswith("agent-") and self.over():
            self.write(f"[{child.name}] exited with code {code} after the run's last episode; "
                       "not restarted (its final snapshot is on disk)")  # fmt: skip
            self.left[child.name] = code
            return
        if child.restarts >= self.limit or code in NOT_RESTARTED:
            raise ChildFailed(
                f"{child.name} exited with code {code}"
                + (f" after {child.restarts} restarts" if self.limit else "")
                + "; its last lines:\n"
                + "\n".join(f"  {line}" for line in child.tail)
            )
        delay = self.backoff * 2**child.restarts
        self.write(f"[{child.name}] exited with code {code}; restart {child.restarts + 1}/"
                   f"{self.limit} in {delay:.1f}s")  # fmt: skip
        time.sleep(delay)
        if child.name.startswith("agent-") and self.over():
            self.write(f"[{child.name}] not restarted after all: the run's last episode is over")
            self.left[child.name] = code
            return
        argv = child.argv
        if child.name == "world" and "--resume" not in argv:
            argv = [*argv, "--resume"]
        sup.restart(child, argv)


EVALUATION_FAILED = 3
"""The world's exit code when training finished and its evaluation did not (it wrote why)."""
NOT_RESTARTED = (2, EVALUATION_FAILED)
"""Exit codes a restart cannot help: 2, bad input or usage; 3, a failed evaluation."""
