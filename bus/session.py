"""Zenoh sessions: configuration from a JSON5 file and/or flags, always closed after use.

Multicast scouting is off unless asked for (``--multicast``): processes find each other
through the endpoints they are given, typically one router per site.

Zenoh's shared-memory transport is off too (unless a config file turns it on): with it, every
process that puts a payload of 3 KiB or more creates a 16 MiB pool, and every process on the
same host that receives such payloads maps the pools of all its senders.  An agent mapped
three of them (48 MiB of its 121 MiB) under a flood of large messages; wolfpack's large
messages (snapshots) are rare and its per-tick ones are far below 3 KiB, so the copy over
loopback costs nothing that matters.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
from collections.abc import Sequence
from pathlib import Path

import zenoh

log = logging.getLogger("wolfpack.bus")

MODES = ("peer", "client", "router")


def make_config(
    config_file: str | Path | None = None,
    *,
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast: bool = False,
) -> zenoh.Config:
    """A zenoh.Config: the file's settings (if any), then the flags on top."""
    if config_file is not None:
        p = Path(config_file)
        if not p.is_file():
            raise FileNotFoundError(f"Zenoh config file not found: {p}")
        try:
            conf = zenoh.Config.from_file(str(p))
        except Exception as exc:  # zenoh raises its own error type for bad JSON5
            raise ValueError(f"Zenoh config {p}: {zenoh_config_error(exc, p)}") from None
    else:
        conf = zenoh.Config()
    if mode is not None:
        if mode not in MODES:
            raise ValueError(f"Zenoh mode {mode!r} is not one of {MODES}")
        conf.insert_json5("mode", json.dumps(mode))
    if config_file is None or multicast:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if config_file is None:
        conf.insert_json5("transport/shared_memory/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    elif mode == "client":
        # a client listens on nothing, even from a peer's config (Zenoh would bind its
        # endpoint, in use by that peer: a secure run's watchers use the viewer's config)
        conf.insert_json5("listen/endpoints", "[]")
    return conf


LINKS = ("tcp", "tls", "udp", "quic", "ws", "unixsock-stream", "unixpipe", "vsock", "serial")
"""Zenoh's link protocols (what an endpoint may start with)."""


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` if it looks like a Zenoh endpoint (``tcp/HOST:PORT``, ``tls/...``), else a
    ValueError saying what one looks like."""
    proto, sep, addr = str(endpoint).partition("/")
    if not sep or not addr or proto not in LINKS:
        raise ValueError(
            f"{endpoint!r} is not a Zenoh endpoint: expected PROTOCOL/ADDRESS such as "
            f"tcp/127.0.0.1:7447 or tls/router.lab:7447 (protocols: {', '.join(LINKS)})"
        )
    return endpoint


_ZENOH_CONFIG_ERROR = re.compile(
    r'msg: "((?:[^"\\]|\\.)*)", location: Some\(Location \{ line: (\d+), column: (\d+)'
)


def zenoh_config_error(exc: Exception, path: Path) -> str:
    """Zenoh's config error without its Rust debug dressing, with the offending line."""
    text = str(exc)
    m = _ZENOH_CONFIG_ERROR.search(text)
    if m is None:
        return re.sub(r" at /\S+\.rs:\d+\.?", "", text).strip()
    msg, line, col = m[1].replace('\\"', '"'), int(m[2]), int(m[3])
    try:
        src = path.read_text().splitlines()[line - 1].strip()
    except (OSError, IndexError, UnicodeDecodeError):
        src = ""
    return f"{msg} (line {line}, column {col}" + (f": {src}" if src else "") + ")"


def add_session_args(p: argparse.ArgumentParser, *, default_mode: str = "peer") -> None:
    g = p.add_argument_group("Zenoh session")
    g.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file")
    g.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help=f"Zenoh mode (default {default_mode}, or the config file's)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    g.add_argument("--multicast", action="store_true", help="enable multicast scouting")
    p.set_defaults(default_mode=default_mode)


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    mode = args.mode
    if mode is None and args.zenoh_config is None:
        mode = args.default_mode
    return make_config(
        args.zenoh_config,
        mode=mode,
        connect=args.connect,
        listen=args.listen,
        multicast=args.multicast,
    )


LINK_WAIT = 5.0
"""Seconds a new session waits for a link to one of its ``connect`` endpoints."""
REFUSED_FOR = 2.0
"""Seconds every TCP endpoint refuses connections before a new session gives up on them."""


def open_session(conf: zenoh.Config, *, link_wait: float = LINK_WAIT) -> zenoh.Session:
    """``with open_session(conf) as session:`` (zenoh sessions are context managers).

    A session told to connect somewhere (a client or peer with ``connect`` endpoints) must
    reach one of them: a client fails at once, a peer once every endpoint has refused
    connections for ``REFUSED_FOR`` seconds or none linked within ``link_wait``, with a
    ConnectionError naming the endpoints (Zenoh itself would have a peer wait alone)."""
    endpoints = connect_endpoints(conf)
    log.debug("opening a Zenoh session%s", f" to {', '.join(endpoints)}" if endpoints else "")
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        why = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc)).strip()  # Rust's source location
        if endpoints and "Unable to connect to any of" in why:
            raise ConnectionError(unreachable(endpoints)) from exc
        raise ConnectionError(f"could not open a Zenoh session: {why}") from exc
    if endpoints and _mode(conf) != "router":
        waited = _wait_for_link(session, endpoints, link_wait)
        if waited is not None:
            session.close()
            raise ConnectionError(unreachable(endpoints, waited))
    return session


def unreachable(endpoints: Sequence[str], after: float | None = None) -> str:
    """The error of a session that reached none of ``endpoints``."""
    within = f" within {after:g}s" if after is not None else ""
    return (
        f"could not open a Zenoh session: cannot reach {', '.join(endpoints)}{within}: nothing "
        "answers there (is the router up there, and --connect right?)"
    )


def connect_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints ``conf`` connects to (this mode's, where a config gives them per mode)."""
    try:
        found = json.loads(conf.get_json("connect/endpoints"))
    except (ValueError, TypeError):
        return []
    if isinstance(found, dict):  # per-mode endpoints: {"router": [...], "peer": [...], ...}
        found = found.get(_mode(conf) or "peer", [])
    return [str(e) for e in found] if isinstance(found, list) else []


def _mode(conf: zenoh.Config) -> str | None:
    try:
        return json.loads(conf.get_json("mode"))
    except (ValueError, TypeError):
        return None


def _wait_for_link(session: zenoh.Session, endpoints: Sequence[str], timeout: float):
    """None once ``session`` links to a router or peer; else the seconds it waited (every
    endpoint refused connections for REFUSED_FOR seconds, or ``timeout`` passed)."""
    import time

    t0 = time.monotonic()
    refusing = True  # every endpoint refuses (a TCP probe says so), as far as we know yet
    while True:
        info = session.info
        if list(info.routers_zid()) or list(info.peers_zid()):
            return None
        now = time.monotonic()
        if now - t0 >= timeout:
            return round(now - t0, 1)
        if refusing:
            if not all(_refuses(e) for e in endpoints):
                refusing = False  # something listens, or we cannot tell: Zenoh decides
            elif now - t0 >= REFUSED_FOR:
                return round(now - t0, 1)
        time.sleep(0.1)


def _refuses(endpoint: str) -> bool | None:
    """Whether a TCP-based endpoint refuses connections now (None: not one we can probe)."""
    import socket

    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.split("#")[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return None
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=0.5):
            return False
    except ConnectionRefusedError:
        return True
    except OSError:  # unreachable, timed out, a name that does not resolve: Zenoh decides
        return None


def payload_bytes(sample_or_query) -> bytes:
    """The payload of a sample or query as bytes (b"" if there is none)."""
    p = sample_or_query.payload
    return b"" if p is None else p.to_bytes()


def query_one(session: zenoh.Session, key: str, decode, *, timeout: float, retry: float = 0.2):
    """Query ``key`` until a reply decodes with ``decode`` or ``timeout`` seconds pass.

    Returns the decoded message, or raises TimeoutError naming the key and the last problem.
    """
    import time

    deadline = time.monotonic() + timeout
    last = "no reply"
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"no valid reply on {key} within {timeout}s ({last})")
        for reply in session.get(key, timeout=min(1.0, max(left, 0.05))):
            if reply.ok is None:
                last = f"error reply: {payload_bytes(reply.err)!r}"
                continue
            try:
                return decode(payload_bytes(reply.ok))
            except ValueError as exc:
                last = str(exc)
                log.warning("ignoring a bad reply on %s: %s", key, exc)
        time.sleep(retry)


def wait_alive(session: zenoh.Session, key: str, *, timeout: float) -> bool:
    """Whether a liveliness token on ``key`` is (or becomes, within ``timeout`` seconds)
    declared: a process announces its token once it serves, so this waits for it to."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        replies = session.liveliness().get(key, timeout=min(1.0, max(left, 0.05)))
        if any(r.ok is not None for r in replies):
            return True
        if left <= 0:
            return False
        time.sleep(0.05)
