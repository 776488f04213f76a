"""TCP ports on this machine for the bus's endpoints: a free one to listen on, and waiting
until a process listens on one (the launcher, the tests and the benchmarks share these)."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on now, chosen by the system (another process may still
    take it before it is used)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def wait_for_port(
    port: int,
    *,
    host: str = "127.0.0.1",
    timeout: float = 15.0,
    exited: Callable[[], int | None] | None = None,
) -> None:
    """Return once ``host:port`` accepts a TCP connection.  ``exited`` (e.g. the listening
    process's ``poll``) is asked before every try: ChildProcessError once it returns an exit
    code; TimeoutError after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        code = exited() if exited is not None else None
        if code is not None:
            raise ChildProcessError(f"exited with code {code} before listening on {host}:{port}")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listens on {host}:{port} after {timeout:g}s")
