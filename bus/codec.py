"""The codec of the wire contract: versioned msgpack maps, validated on decode.

Every message is a msgpack map with ``"v"`` (the schema version of its kind,
``Message.schema_version``) and ``"kind"`` (the message type) beside its fields.  Decoding checks,
in order: payload size, msgpack, map, version, kind, then every field's type and range.  Any
failure raises :class:`MessageError`, whose ``reason`` says which check failed (for drop
counters); a kind this build retired in favour of this one is refused as a version.  Unknown
extra fields are ignored, so a minor addition does not need a new
version; a change that old readers would misread gets a new version of that kind only, and
a version (or a kind) this build no longer speaks is refused saying what changed.

The message families live beside this module: :mod:`bus.ticks` (the lockstep's ``obs`` and
``act``), :mod:`bus.control` (queries the world sends an agent), :mod:`bus.run` (what a run
tells its observers) and :mod:`bus.approximation` (the approximator service's);
:mod:`bus.messages` lists them all.
"""

from __future__ import annotations

import math
from dataclasses import field, fields
from typing import Any, ClassVar, TypeVar

import msgpack

from bus.errors import ReasonError

_packb = msgpack.packb

SCHEMA_VERSION = 1  # the version of every kind that never changed
I63 = 2**63
I31 = 2**31
MAX_VECTOR = 4096


class MessageError(ReasonError, ValueError):
    """A payload that is not a valid message; ``reason`` is one of oversized, malformed,
    version, kind, field, range."""


# -- field validators: return the normalised value or raise MessageError("field"|"range") ----
def uint(name: str, v: Any) -> int:
    if v.__class__ is not int:
        raise MessageError("field", f"{name} must be an int, got {type(v).__name__}")
    if not 0 <= v < I63:
        raise MessageError("range", f"{name} = {v} outside [0, 2^63)")
    return v


def number(name: str, v: Any) -> float:
    if v.__class__ is float or v.__class__ is int:
        f = float(v)
        if math.isfinite(f):
            return f
        raise MessageError("range", f"{name} must be finite, got {v}")
    raise MessageError("field", f"{name} must be a number, got {type(v).__name__}")


def _instance_of(kind: type, what: str):
    """The validator of a field holding a ``kind`` (``what`` names it in the error)."""

    def check(name: str, v: Any):
        if not isinstance(v, kind):
            raise MessageError("field", f"{name} must be {what}, got {type(v).__name__}")
        return v

    return check


boolean = _instance_of(bool, "a bool")  # bool has no subclasses: ints are refused
string = _instance_of(str, "a string")
blob = _instance_of(bytes, "bytes")
mapping = _instance_of(dict, "a map")


def ints(name: str, v: Any) -> tuple[int, ...]:
    if (v.__class__ is not list and v.__class__ is not tuple) or len(v) > MAX_VECTOR:
        raise MessageError("field", f"{name} must be a list of at most {MAX_VECTOR} ints")
    if not v:
        return ()
    if not all(x.__class__ is int for x in v):
        bad = next(x for x in v if x.__class__ is not int)
        raise MessageError("field", f"{name} must hold ints, got {type(bad).__name__}")
    if min(v) < -I31 or max(v) >= I31:
        raise MessageError("range", f"{name} has an element outside the 32-bit range")
    return tuple(v)


def numbers(name: str, v: Any) -> tuple[float, ...]:
    if not isinstance(v, list | tuple) or len(v) > MAX_VECTOR:
        raise MessageError("field", f"{name} must be a list of at most {MAX_VECTOR} numbers")
    return tuple(number(name, x) for x in v)


def optional_action(name: str, v: Any) -> int | None:
    if v is None:
        return None
    if v.__class__ is not int:
        raise MessageError("field", f"{name} must be an int or nil, got {type(v).__name__}")
    if not 0 <= v < 65536:
        raise MessageError("range", f"{name} = {v} outside [0, 65536)")
    return v


def field_of(validator, doc: str = ""):
    return field(metadata={"check": validator, "doc": doc})


def optional_field(validator, doc: str = ""):
    """A field a sender may leave out (or send as nil): it decodes as None."""
    return field(default=None, metadata={"check": validator, "doc": doc, "optional": True})


def optional_uint(name: str, v: Any) -> int | None:
    return None if v is None else uint(name, v)


# -- the messages ------------------------------------------------------------------------------
_SCHEMAS: dict[type, tuple[tuple[str, Any, bool], ...]] = {}


def _schema(cls: type) -> tuple[tuple[str, Any, bool], ...]:
    """(field name, validator, optional) of a message class, computed once."""
    s = _SCHEMAS.get(cls)
    if s is None:
        s = _SCHEMAS[cls] = tuple(
            (f.name, f.metadata["check"], f.metadata.get("optional", False)) for f in fields(cls)
        )
    return s


_OPTIONALS: dict[type, tuple[str, ...]] = {}


def _optional_fields(cls: type) -> tuple[str, ...]:
    o = _OPTIONALS.get(cls)
    if o is None:
        o = _OPTIONALS[cls] = tuple(name for name, _, optional in _schema(cls) if optional)
    return o


class Message:
    """Base of every message: encode to / decode from msgpack bytes."""

    kind: ClassVar[str]
    max_bytes: ClassVar[int]
    schema_version: ClassVar[int] = SCHEMA_VERSION
    # earlier versions of this kind, and what changed since (for the error old peers get)
    retired: ClassVar[dict[int, str]] = {}
    # other versions of this kind that this build speaks through another class
    siblings: ClassVar[dict[int, str]] = {}
    # kinds this build no longer speaks that this kind replaced, and what changed
    retired_kinds: ClassVar[dict[str, str]] = {}
    # msgpack arrays decode as tuples (the hot messages, whose fields are tuples): the same
    # maps are accepted, only the copy of every list into a tuple is saved
    arrays_as_tuples: ClassVar[bool] = False

    def encode(self) -> bytes:
        # the instance dict holds exactly the fields, in order; msgpack packs tuples as arrays
        body = {"v": self.schema_version, "kind": self.kind, **self.__dict__}
        for name in _optional_fields(type(self)):  # an optional field left unset is left out
            if body[name] is None:
                del body[name]
        data = msgpack.packb(body, use_bin_type=True)
        if len(data) > self.max_bytes:
            raise MessageError(
                "oversized", f"{self.kind} message of {len(data)} bytes > {self.max_bytes}"
            )
        return data

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview):
        return cls._from_body(cls._body(payload))

    @classmethod
    def _body(cls, payload: bytes | bytearray | memoryview) -> dict:
        """Size, msgpack, map, version and kind checks; the map itself."""
        if len(payload) > cls.max_bytes:
            raise MessageError(
                "oversized", f"{cls.kind} payload of {len(payload)} bytes > {cls.max_bytes}"
            )
        try:
            body = msgpack.unpackb(
                payload,
                use_list=not cls.arrays_as_tuples,
                raw=False,
                strict_map_key=True,
                max_str_len=cls.max_bytes,
                max_bin_len=cls.max_bytes,
                max_array_len=MAX_VECTOR,
                max_map_len=1024,
            )
        except Exception as exc:  # msgpack raises many ValueError subclasses and more
            raise MessageError("malformed", f"{cls.kind}: not msgpack ({exc})") from None
        if body.__class__ is not dict:
            raise MessageError(
                "malformed", f"{cls.kind}: expected a map, got {type(body).__name__}"
            )
        v, kind = body.get("v"), body.get("kind")
        if kind.__class__ is str and kind != cls.kind and kind in cls.retired_kinds:
            raise MessageError("version", f"{kind!r} is retired: {cls.retired_kinds[kind]}")
        if v.__class__ is not int or v != cls.schema_version:
            why = (cls.retired.get(v) or cls.siblings.get(v)) if v.__class__ is int else None
            raise MessageError(
                "version",
                f"{cls.kind}: schema version {v!r}, this build speaks {cls.schema_version}"
                + (f" (version {v} {why})" if why else ""),
            )
        if kind != cls.kind:
            raise MessageError("kind", f"expected a {cls.kind} message, got {kind!r}")
        return body

    @classmethod
    def _from_body(cls, body: dict):
        """Validate every field with its validator (the reference path; the hot messages
        have an inline fast path that accepts exactly the same maps)."""
        values = {}
        for name, check, optional in _schema(cls):
            if name not in body:
                if optional:
                    values[name] = None
                    continue
                raise MessageError("field", f"{cls.kind}: missing field {name!r}")
            values[name] = check(name, body[name])
        return cls._fill(values)

    @classmethod
    def _fill(cls, values: dict):
        """A message from validated values, without re-running the frozen __init__."""
        msg = object.__new__(cls)
        msg.__dict__.update(values)
        return msg


# -- lists with one entry per lane of a tick -------------------------------------------------
MAX_LANES = 1024
"""Lanes of one tick (replicas of a training run, or starts an evaluation plays at once)."""


def lane_list(name: str, v: Any) -> list | tuple:
    """A msgpack array of 1 to MAX_LANES entries (a tuple where the message decodes arrays as
    tuples)."""
    if (v.__class__ is not list and v.__class__ is not tuple) or not 1 <= len(v) <= MAX_LANES:
        raise MessageError("field", f"{name} must be a list of 1-{MAX_LANES} entries")
    return v


def lanes_of(validator):
    """A validator of a per-lane list whose entries ``validator`` checks."""
    return lambda name, v: tuple(validator(name, x) for x in lane_list(name, v))


def same_lengths(kind: str, values: dict, names: tuple[str, ...]) -> None:
    n = len(values[names[0]])
    if any(len(values[k]) != n for k in names):
        raise MessageError("field", f"{kind}: {', '.join(names)} must have one entry per lane")


def check_actions(actions: tuple, n_actions: int, lanes: int) -> None:
    """One action (or None) per lane, each in the world's action space."""
    if len(actions) != lanes:
        raise MessageError("field", f"{len(actions)} actions for {lanes} lanes")
    for a in actions:
        if a is not None and a >= n_actions:
            raise MessageError("range", f"action {a} outside 0..{n_actions - 1}")


# -- names from a fixed set, counts, messages inside messages --------------------------------
def one_of(name: str, v: Any, allowed: tuple[str, ...]) -> str:
    s = string(name, v)
    if s not in allowed:
        raise MessageError("range", f"{name} {s!r} is not one of {list(allowed)}")
    return s


def some_of(name: str, v: Any, allowed: tuple[str, ...]) -> tuple[str, ...]:
    """A list of 1 to len(allowed) distinct names of ``allowed``."""
    if v.__class__ is not list or not 1 <= len(v) <= len(allowed):
        raise MessageError("field", f"{name} must be a list of 1-{len(allowed)} names")
    out = tuple(one_of(name, m, allowed) for m in v)
    if len(set(out)) != len(out):
        raise MessageError("range", f"{name} names one twice")
    return out


def counts(name: str, v: Any) -> dict[str, int]:
    """A map of reason -> count (at most 64 reasons)."""
    d = mapping(name, v)
    if len(d) > 64:
        raise MessageError("field", f"{name} must hold at most 64 reasons")
    return {string(f"{name} key", k): uint(f"{name}[{k!r}]", n) for k, n in d.items()}


def maps(name: str, v: Any) -> tuple[dict, ...]:
    if v.__class__ is not list or len(v) > 64:
        raise MessageError("field", f"{name} must be a list of at most 64 maps")
    return tuple(mapping(name, m) for m in v)


M = TypeVar("M", bound=Message)


def inner_messages(name: str, items: list, cls: type[M]) -> list[M]:
    """Messages of kind ``cls`` carried as maps inside another message (a history page, a
    batch of states): each checked for its own schema version and kind, then its fields."""
    out = []
    for item in items:
        if item.__class__ is not dict:
            raise MessageError("field", f"{name} must hold {cls.kind} maps")
        ver = item.get("v")
        if ver.__class__ is not int or ver != cls.schema_version:
            raise MessageError("version", f"{name}: a {cls.kind} of schema version {ver!r}")
        if item.get("kind") != cls.kind:
            got = item.get("kind")
            raise MessageError("kind", f"{name}: expected {cls.kind} maps, got {got!r}")
        out.append(cls._from_body(item))
    return out
