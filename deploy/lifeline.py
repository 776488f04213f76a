"""A process's ties to what it serves: its parent (``wolfpack up``) and its links.

A child of ``wolfpack up`` must end when ``up`` ends, however ``up`` ends (Ctrl-C, an error,
``kill -9``, the OOM killer).  The supervisor names itself in the child's environment
(:data:`PARENT_ENV`); at start-up the child (:func:`follow_parent`)

* asks the kernel for SIGTERM when its parent goes (``prctl(PR_SET_PDEATHSIG)``), so it
  unwinds at once (sessions closed, stats written), and checks that the parent did not go
  before that request (a parent killed while the child was starting);
* watches its parent's pid on a thread, for what PDEATHSIG misses (the signal follows the
  parent *thread* that started the child, and a handler may have been replaced): once the
  parent is gone it signals itself and, should unwinding hang, exits hard a few seconds later.

A world or an agent whose router and every peer are gone (:func:`watch_links`) stops with an
error naming its endpoints rather than waiting out its timeouts alone.

The stop reaches the main thread as an exception raised by a signal handler
(:class:`Stranded`, a BaseException like KeyboardInterrupt, so no ``except Exception`` on the
way swallows it); ``deploy.cli`` turns it into one error line and exit code 1.
"""

from __future__ import annotations

import _thread
import ctypes
import logging
import os
import signal
import threading
import time
from collections.abc import Callable

log = logging.getLogger("wolfpack")

PARENT_ENV = "WOLFPACK_PARENT_PID"
"""The supervisor's pid, set in its children's environment (``deploy.supervisor``)."""

PR_SET_PDEATHSIG = 1
HARD_EXIT_AFTER = 3.5
"""Seconds a child whose parent is gone gets to unwind before it exits without unwinding."""


class Stranded(BaseException):
    """This process lost what it serves (its parent, or every link): unwind and exit 1."""


_reason: list[str] = []
stopping = threading.Event()
"""Set once this process has begun to stop (SIGTERM, Stranded): a second stop signal would
cut its unwinding short (the stats it writes on the way out), so it is ignored."""


def begin_stop() -> bool:
    """Whether this is the first stop of this process (and mark that it is stopping)."""
    first = not stopping.is_set()
    stopping.set()
    return first


def _raise_stranded(signum, frame) -> None:
    if begin_stop():
        raise Stranded(_reason[-1] if _reason else "stranded")


def strand(reason: str, *, hard_exit: float | None = None) -> None:
    """Stop the main thread with :class:`Stranded` (``reason``), from any thread; with
    ``hard_exit``, leave the process that many seconds later whatever it is doing."""
    _reason.append(reason)
    if hard_exit is not None:
        timer = threading.Timer(hard_exit, _exit_now, args=(reason,))
        timer.daemon = True
        timer.start()
    if stopping.is_set():  # already unwinding (a SIGTERM came first): let it finish
        return
    if signal.getsignal(signal.SIGUSR1) is _raise_stranded:
        signal.pthread_kill(threading.main_thread().ident, signal.SIGUSR1)
    else:  # install() was not called (not the CLI): a KeyboardInterrupt, after a log line
        log.error("%s", reason)
        _thread.interrupt_main()


def _exit_now(reason: str) -> None:
    os.write(2, f"wolfpack: error: {reason} (exiting without unwinding)\n".encode())
    os._exit(1)


def install() -> None:
    """The handler that turns :func:`strand` into :class:`Stranded` (main thread only)."""
    signal.signal(signal.SIGUSR1, _raise_stranded)


def follow_parent(poll: float = 0.25) -> int | None:
    """If a supervisor started this process (:data:`PARENT_ENV`), end with it; returns its
    pid (None if no supervisor did).  Call first thing in the main thread."""
    value = os.environ.pop(PARENT_ENV, None)  # not passed on to our own children
    if not value or not value.isdigit():
        return None
    parent = int(value)
    _set_pdeathsig(signal.SIGTERM)
    if os.getppid() != parent:  # it went before the request above took effect
        _exit_now(f"the supervisor (pid {parent}) is gone")
    install()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll)
        strand(f"the supervisor (pid {parent}) is gone", hard_exit=HARD_EXIT_AFTER)

    threading.Thread(target=watch, name="parent watch", daemon=True).start()
    return parent


def _set_pdeathsig(sig: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            log.debug("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
    except (OSError, AttributeError):  # not Linux: the pid watch alone
        log.debug("no prctl here; following the parent by its pid only")


def linked(session) -> bool:
    """Whether ``session`` has a router or a peer now."""
    info = session.info
    return bool(list(info.routers_zid()) or list(info.peers_zid()))


def watch_links(
    session,
    endpoints: list[str],
    *,
    alone_for: float,
    what: str,
    poll: float = 0.5,
    on_alone: Callable[[str], None] | None = None,
) -> threading.Event:
    """Watch ``session`` on a thread: once it has had no router and no peer for
    ``alone_for`` seconds (its ``endpoints``, where the router was, are gone), stop this
    process with an error saying so (:func:`strand`, or ``on_alone(reason)``).  Set the
    returned event to stop watching (before the session is closed)."""
    stop = threading.Event()
    on_alone = on_alone or (lambda why: strand(why, hard_exit=HARD_EXIT_AFTER * 3))
    if threading.current_thread() is threading.main_thread():
        install()

    def watch() -> None:
        alone_since = None
        while not stop.wait(poll):
            try:
                ok = linked(session)
            except Exception:  # the session is closing
                return
            if ok:
                alone_since = None
                continue
            now = time.monotonic()
            alone_since = alone_since or now
            if now - alone_since >= alone_for:
                on_alone(
                    f"{what} lost every link for {alone_for:g}s: nothing answers at "
                    f"{', '.join(endpoints)} and no peer is left"
                )
                return

    threading.Thread(target=watch, name="link watch", daemon=True).start()
    return stop
