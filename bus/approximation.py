"""Messages of the approximator service: ``approximator/fit`` and ``approximator/act``
queries and their replies, the ``approximator/answers`` feed, and the error reply every
queryable of a run sends when it refuses a request."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from bus.codec import (
    Message,
    MessageError,
    field_of,
    ints,
    mapping,
    maps,
    number,
    numbers,
    one_of,
    some_of,
    string,
    uint,
)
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


@dataclass(frozen=True)
class ActRequest(Message):
    """client -> ``approximator/act``: a batch of states (observation vectors) and a method."""

    kind: ClassVar[str] = "act_query"
    max_bytes: ClassVar[int] = 512 * 1024
    states: tuple[tuple[int, ...], ...] = field_of(_states, f"1-{MAX_BATCH} observation vectors")
    method: str = field_of(_method, "kernel or mlp")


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
