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


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """``with open_session(conf) as session:`` (zenoh sessions are context managers)."""
    try:
        return zenoh.open(conf)
    except Exception as exc:
        why = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc)).strip()  # Rust's source location
        raise ConnectionError(f"could not open a Zenoh session: {why}") from exc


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
