"""TCP ports on this machine for the bus's endpoints: a free one to listen on, and waiting
until a process listens on one (the launcher, the tests and the benchmarks share these)."""

from __future__ import annotations

import os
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


def port_taken(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something listens on ``host:port`` now (a bind with SO_REUSEADDR fails only
    for a listener, not for connections of a closed one lingering in TIME_WAIT)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def listens(pid: int, port: int) -> bool | None:
    """Whether process ``pid`` has a TCP socket listening on ``port`` (read from /proc), or
    None where /proc cannot say."""
    inodes = set()
    try:
        for table in ("/proc/net/tcp", "/proc/net/tcp6"):
            with open(table) as f:
                next(f)
                for line in f:
                    cols = line.split()
                    if cols[3] == "0A" and int(cols[1].rsplit(":", 1)[1], 16) == port:
                        inodes.add(f"socket:[{cols[9]}]")
        fds = os.listdir(f"/proc/{pid}/fd")
    except (OSError, ValueError, IndexError, StopIteration):
        return None
    for fd in fds:
        try:
            if os.readlink(f"/proc/{pid}/fd/{fd}") in inodes:
                return True
        except OSError:
            continue
    return False
