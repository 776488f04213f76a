"""The learners' snapshot container: versioned msgpack, arrays as raw little-endian bytes.

Layout (version 1)::

    {"format": "wolfpack.<kind>", "version": 1, "crc32": <crc of body>, "body": <bytes>}

    body = {"n_actions": int, "config": {hyper-parameters}, "epsilon": float, "episodes": int,
            "n_states": int, "state_width": 0 for int states | k for k-tuples,
            "states": <i8[n] or i8[n*k]>, <each table of the format>: <f8[n*A]>,
            "visits": <i8[n]>,
            "trace": {"rows": <i8[m]>, "actions": <i8[m]>, "values": <f8[m]>},
            "rng": {"version": int, "words": <u4[...]>, "gauss": float | None}}

Every learner shares the container; its format name says which per-action tables the body
holds (:data:`TABLES`: WoLF-PHC's "q", "pi", "pi_bar"; PHC's "q", "pi"; the Q-learners'
"q").  Rows of every table follow ``states``, in first-visit order, so the bytes are a pure
function of the learning history.  Readers in other languages need only msgpack and a CRC-32.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import msgpack
import numpy as np

FORMAT = "wolfpack.wolf-phc"  # the default learner's format
TABLES: dict[str, tuple[str, ...]] = {
    FORMAT: ("q", "pi", "pi_bar"),
    "wolfpack.phc": ("q", "pi"),
    "wolfpack.q": ("q",),
    "wolfpack.hysteretic": ("q",),
}
"""The per-action float tables of each format, in the order the body holds them."""
VERSION = 1
MAX_SNAPSHOT_BYTES = 1 << 30


class SnapshotError(ValueError):
    """The bytes are not a valid learner snapshot this build can read."""


@dataclass(frozen=True)
class Snapshot:
    n_actions: int
    config: dict
    epsilon: float
    episodes: int
    states: list
    tables: dict[str, np.ndarray]
    trace: list[tuple[int, int, float]]
    rng_state: tuple
    format: str = FORMAT


def _states_to_array(states: list) -> tuple[np.ndarray, int]:
    if not states:
        return np.zeros(0, dtype="<i8"), 0
    first = states[0]
    if isinstance(first, int):
        if not all(isinstance(s, int) for s in states):
            raise SnapshotError("states mix ints and other types; snapshots need one kind")
        try:
            return np.array(states, dtype="<i8"), 0
        except OverflowError as exc:
            raise SnapshotError("an int state does not fit in 64 bits") from exc
    if isinstance(first, tuple):
        width = len(first)
        if width == 0 or any(not isinstance(s, tuple) or len(s) != width for s in states):
            raise SnapshotError("tuple states must all have the same non-zero length")
        try:
            arr = np.array(states, dtype="<i8")
        except (OverflowError, ValueError, TypeError) as exc:
            raise SnapshotError(f"tuple states must hold 64-bit ints: {exc}") from exc
        return arr.reshape(-1), width
    raise SnapshotError(f"cannot snapshot states of type {type(first).__name__}")


def pack_snapshot(
    *,
    n_actions: int,
    config: dict,
    epsilon: float,
    episodes: int,
    states: list,
    tables: dict[str, np.ndarray],
    trace: list[tuple[tuple[int, int], float]],
    rng_state: tuple,
    format_name: str = FORMAT,
) -> bytes:
    names = TABLES[format_name]
    state_arr, width = _states_to_array(states)
    rng_version, words, gauss = rng_state
    body = {
        "n_actions": n_actions,
        "config": config,
        "epsilon": float(epsilon),
        "episodes": int(episodes),
        "n_states": len(states),
        "state_width": width,
        "states": state_arr.tobytes(),
        **{name: tables[name].astype("<f8").tobytes() for name in names},
        "visits": tables["visits"].astype("<i8").tobytes(),
        "trace": {
            "rows": np.array([k[0] for k, _ in trace], dtype="<i8").tobytes(),
            "actions": np.array([k[1] for k, _ in trace], dtype="<i8").tobytes(),
            "values": np.array([v for _, v in trace], dtype="<f8").tobytes(),
        },
        "rng": {
            "version": int(rng_version),
            "words": np.array(words, dtype="<u4").tobytes(),
            "gauss": gauss,
        },
    }
    raw = msgpack.packb(body, use_bin_type=True)
    return msgpack.packb(
        {"format": format_name, "version": VERSION, "crc32": zlib.crc32(raw), "body": raw},
        use_bin_type=True,
    )


def _array(body: dict, key: str, dtype: str, count: int) -> np.ndarray:
    buf = body.get(key)
    if not isinstance(buf, bytes):
        raise SnapshotError(f"snapshot field {key!r} is missing or not bytes")
    item = np.dtype(dtype).itemsize
    if len(buf) != item * count:
        raise SnapshotError(f"snapshot field {key!r} has {len(buf)} bytes, expected {item * count}")
    return np.frombuffer(buf, dtype=dtype).copy()


def _outer(data: bytes) -> dict:
    """The checked container of snapshot bytes: a known format, this version, the CRC."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise SnapshotError(f"a snapshot is bytes, got {type(data).__name__}")
    if len(data) > MAX_SNAPSHOT_BYTES:
        raise SnapshotError(f"snapshot of {len(data)} bytes exceeds {MAX_SNAPSHOT_BYTES}")
    try:
        outer = msgpack.unpackb(bytes(data), raw=False)
    except (ValueError, msgpack.UnpackException) as exc:
        raise SnapshotError(f"not msgpack, or truncated: {exc}") from exc
    name = outer.get("format") if isinstance(outer, dict) else None
    if not isinstance(name, str) or name not in TABLES:
        found = outer.get("format") if isinstance(outer, dict) else type(outer).__name__
        raise SnapshotError(
            f"not a wolfpack learner snapshot (format {found!r}; known: {', '.join(TABLES)})"
        )
    version = outer.get("version")
    if version != VERSION:
        raise SnapshotError(f"snapshot version {version!r}; this build reads version {VERSION}")
    raw = outer.get("body")
    if not isinstance(raw, bytes) or outer.get("crc32") != zlib.crc32(raw):
        raise SnapshotError("snapshot body is corrupt (CRC-32 mismatch)")
    return outer


def snapshot_format(data: bytes) -> str:
    """The format name of snapshot bytes (the container checked, the body not decoded)."""
    return _outer(data)["format"]


def unpack_snapshot(data: bytes, expect: str | None = None) -> Snapshot:
    """Decode and check snapshot bytes of any format in :data:`TABLES` (only ``expect``, if
    given); every problem is a SnapshotError naming the cause."""
    outer = _outer(data)
    found = outer["format"]
    if expect is not None and found != expect:
        raise SnapshotError(f"a {found} snapshot, not {expect} (learner.load_learner reads any)")
    raw = outer["body"]
    try:
        body = msgpack.unpackb(raw, raw=False)
        n_actions = int(body["n_actions"])
        n = int(body["n_states"])
        width = int(body["state_width"])
        config = dict(body["config"])
        epsilon = float(body["epsilon"])
        episodes = int(body["episodes"])
        trace_body = body["trace"]
        rng_body = body["rng"]
    except (KeyError, TypeError, ValueError, msgpack.UnpackException) as exc:
        raise SnapshotError(f"snapshot body is malformed: {exc!r}") from exc
    if n_actions < 2 or n < 0 or width < 0:
        raise SnapshotError("snapshot has impossible sizes")
    flat = _array(body, "states", "<i8", n * max(width, 1))
    states: list = (
        flat.tolist() if width == 0 else [tuple(r) for r in flat.reshape(n, width).tolist()]
    )
    tables = {
        name: _array(body, name, "<f8", n * n_actions).reshape(n, n_actions)
        for name in TABLES[found]
    }
    tables["visits"] = _array(body, "visits", "<i8", n)
    m = len(trace_body.get("rows", b"")) // 8 if isinstance(trace_body, dict) else -1
    if m < 0:
        raise SnapshotError("snapshot trace is malformed")
    rows = _array(trace_body, "rows", "<i8", m).tolist()
    acts = _array(trace_body, "actions", "<i8", m).tolist()
    vals = _array(trace_body, "values", "<f8", m).tolist()
    try:
        words = np.frombuffer(rng_body["words"], dtype="<u4").tolist()
        rng_state = (int(rng_body["version"]), tuple(words), rng_body["gauss"])
    except (KeyError, TypeError, ValueError) as exc:
        raise SnapshotError(f"snapshot generator state is malformed: {exc!r}") from exc
    return Snapshot(
        n_actions=n_actions,
        config=config,
        epsilon=epsilon,
        episodes=episodes,
        states=states,
        tables=tables,
        trace=list(zip(rows, acts, vals, strict=True)),
        rng_state=rng_state,
        format=found,
    )
