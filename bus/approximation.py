"""Messages of the approximator service: ``approximator/fit`` and ``approximator/act``
queries and their replies, the ``approximator/answers`` feed, and the error reply every
queryable of a run sends when it refuses a request."""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import chain
from typing import Any, ClassVar

from bus.codec import (
    I31,
    I63,
    MAX_VECTOR,
    Message,
    MessageError,
    field_of,
    ints,
    mapping,
    maps,
    number,
    numbers,
    one_of,
    optional_field,
    optional_uint,
    some_of,
    string,
    uint,
)
from bus.codec import _packb as packb
from bus.run import agent_ids
from bus.ticks import APPROX_METHODS

MAX_BATCH = 1024  # states in one approximator/act query


def _method(name: str, v: Any) -> str:
    return one_of(name, v, APPROX_METHODS)


def _methods(name: str, v: Any) -> tuple[str, ...]:
    return some_of(name, v, APPROX_METHODS)


def _options(name: str, v: Any) -> dict:
    d = mapping(name, v)
    for k, o in d.items():
        _method(f"{name} key", k)
        mapping(f"{name}.{k}", o)
    return d


def _states(name: str, v: Any) -> tuple[tuple[int, ...], ...]:
    if v.__class__ is not list or not v:
        raise MessageError("field", f"{name} must be a non-empty list of states")
    if len(v) > MAX_BATCH:
        raise MessageError("oversized", f"{name}: {len(v)} states, at most {MAX_BATCH} a query")
    rows = tuple(ints(f"{name}[{i}]", row) for i, row in enumerate(v))
    if len({len(r) for r in rows}) != 1 or not rows[0]:
        raise MessageError("field", f"{name}: every state must have the same non-zero width")
    return rows


def _int_rows(name: str, v: Any) -> tuple[tuple[int, ...], ...]:
    if v.__class__ is not list or len(v) > MAX_BATCH:
        raise MessageError("field", f"{name} must be a list of at most {MAX_BATCH} rows")
    return tuple(ints(f"{name}[{i}]", row) for i, row in enumerate(v))


@dataclass(frozen=True)
class FitRequest(Message):
    """client -> ``approximator/fit``: fit these methods on the latest snapshots."""

    kind: ClassVar[str] = "fit"
    max_bytes: ClassVar[int] = 64 * 1024
    methods: tuple[str, ...] = field_of(_methods, "methods to fit: kernel, mlp")
    options: dict = field_of(_options, "per method, its options (README); {} for the defaults")


@dataclass(frozen=True)
class FitResult(Message):
    """Reply of ``approximator/fit``: one entry per fitted method."""

    kind: ClassVar[str] = "fitted"
    max_bytes: ClassVar[int] = 1024 * 1024
    models: tuple[dict, ...] = field_of(
        maps, "per method: method, version, samples, accuracy, seconds, options"
    )
    snapshots: dict = field_of(mapping, "agent id (as a string) -> episodes of the snapshot used")


def _rows_ok(rows: list) -> bool:
    """Non-empty rows of 32-bit ints (bools excluded), all of one width: the validators'
    checks of a list of rows inline, in a few passes over all elements (the act path)."""
    if not rows:
        return True
    first = rows[0]
    if first.__class__ is not list or not 0 < (width := len(first)) <= MAX_VECTOR:
        return False
    for r in rows:
        if r.__class__ is not list or len(r) != width:
            return False
    flat = list(chain.from_iterable(rows))
    return set(map(type, flat)) == _INT and min(flat) >= -I31 and max(flat) < I31


_INT = {int}


@dataclass(frozen=True)
class ActRequest(Message):
    """client -> ``approximator/act``: a batch of states (observation vectors) and a method;
    optionally the asking agent, whose column alone the reply then carries."""

    kind: ClassVar[str] = "act_query"
    max_bytes: ClassVar[int] = 512 * 1024
    states: tuple[tuple[int, ...], ...] = field_of(_states, f"1-{MAX_BATCH} observation vectors")
    method: str = field_of(_method, "kernel or mlp")
    agent: int | None = optional_field(
        optional_uint, "optional: the asking agent's id; the reply then holds only its actions"
    )

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> ActRequest:
        body = cls._body(payload)
        get = body.get
        states, method, agent = get("states"), get("method"), get("agent")
        # the validators' checks inline, for the maps they accept; anything else takes the
        # reference path, which raises with the precise reason
        if (
            states.__class__ is list
            and 0 < len(states) <= MAX_BATCH
            and method.__class__ is str
            and method in APPROX_METHODS
            and (agent is None or (agent.__class__ is int and 0 <= agent < I63))
            and _rows_ok(states)
        ):
            return cls._fill(
                {"states": tuple(map(tuple, states)), "method": method, "agent": agent}
            )
        return cls._from_body(body)


@dataclass(frozen=True)
class ActResult(Message):
    """Reply of ``approximator/act``: one action per agent per state."""

    kind: ClassVar[str] = "act_result"
    max_bytes: ClassVar[int] = 1024 * 1024
    method: str = field_of(_method)
    version: int = field_of(uint, "version of the model that answered (1, 2, ... per method)")
    agents: tuple[int, ...] = field_of(agent_ids, "agent ids, the order of each row of actions")
    actions: tuple[tuple[int, ...], ...] = field_of(_int_rows, "per state, one action per agent")
    distance: tuple[float, ...] = field_of(
        numbers, "per state, distance to the nearest training state"
    )

    @classmethod
    def pack(
        cls,
        method: str,
        version: int,
        agents: tuple[int, ...],
        actions: tuple[tuple[int, ...], ...],
        distance: tuple[float, ...],
    ) -> bytes:
        """``ActResult(...).encode()`` without building the message (the service's act path):
        the same bytes, for values the service itself produced (no validation); an oversized
        reply is refused as encode refuses it."""
        body = {"v": cls.schema_version, "kind": cls.kind, "method": method, "version": version,
                "agents": agents, "actions": actions, "distance": distance}  # fmt: skip
        data = packb(body, use_bin_type=True)
        if len(data) > cls.max_bytes:
            raise MessageError("oversized", f"{cls.kind} message of {len(data)} bytes > "
                               f"{cls.max_bytes}")  # fmt: skip
        return data

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> ActResult:
        body = cls._body(payload)
        get = body.get
        method, version, agents = get("method"), get("version"), get("agents")
        actions, distance = get("actions"), get("distance")
        if (
            method.__class__ is str
            and method in APPROX_METHODS
            and version.__class__ is int
            and 0 <= version < I63
            and agents.__class__ is list
            and agents
            and len(agents) <= MAX_VECTOR
            and set(map(type, agents)) == _INT
            and min(agents) >= 0
            and max(agents) < I31
            and len(set(agents)) == len(agents)
            and actions.__class__ is list
            and len(actions) <= MAX_BATCH
            and _rows_ok(actions)
            and distance.__class__ is list
            and len(distance) <= MAX_VECTOR
            and all(
                (d.__class__ is float or d.__class__ is int) and math.isfinite(d) for d in distance
            )
        ):
            return cls._fill(
                {
                    "method": method,
                    "version": version,
                    "agents": tuple(agents),
                    "actions": tuple(map(tuple, actions)),
                    "distance": tuple(map(float, distance)),
                }
            )
        return cls._from_body(body)


@dataclass(frozen=True)
class Answer(Message):
    """service -> ``approximator/answers`` after each answered act query (for viewers)."""

    kind: ClassVar[str] = "answer"
    max_bytes: ClassVar[int] = 1024 * 1024
    method: str = field_of(_method)
    version: int = field_of(uint)
    states: tuple[tuple[int, ...], ...] = field_of(_int_rows)
    actions: tuple[tuple[int, ...], ...] = field_of(_int_rows)
    latency_us: float = field_of(number, "from the query's arrival to its reply")


@dataclass(frozen=True)
class ErrorReply(Message):
    """An error reply (``reply_err``) of a queryable: why the request was refused."""

    kind: ClassVar[str] = "error"
    max_bytes: ClassVar[int] = 16 * 1024
    reason: str = field_of(
        string, "malformed, oversized, version, kind, field, range, width, no-model, ..."
    )
    message: str = field_of(string, "what is wrong, for people")
