"""Message schemas of the wire contract: versioned msgpack maps, validated on decode.

Every message is a msgpack map with ``"v"`` (the schema version of its kind,
``Message.schema_version``) and ``"kind"`` (the message type) beside its fields.  Decoding checks,
in order: payload size, msgpack, map, version, kind, then every field's type and range.  Any
failure raises :class:`MessageError`, whose ``reason`` says which check failed (for drop
counters).  Unknown extra fields are ignored, so a minor addition does not need a new
version; a change that old readers would misread gets a new version of that kind only, and
a version this build no longer speaks is refused with what changed.

Versions: ``state`` is 2 (world-agnostic since the arena: the world's ``frame`` replaced the
grid's ``target``); ``obs`` and ``act`` have a version 2 for replicated runs beside version 1;
every other kind is 1 (:data:`SCHEMA_VERSION`).  The evaluation phase added kinds of its own
(``evaluate``, ``evaluating``, ``eval_obs``, ``eval_act``, ``evaluation``) and the optional
``info.evaluation``, so no reader of an older kind can misread them: a build without them
drops them as of an unknown kind.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, TypeVar

import msgpack

from bus.errors import ReasonError

_packb = msgpack.packb

SCHEMA_VERSION = 1  # the version of every kind that never changed
_I63 = 2**63
_I31 = 2**31
MAX_VECTOR = 4096


class MessageError(ReasonError, ValueError):
    """A payload that is not a valid message; ``reason`` is one of oversized, malformed,
    version, kind, field, range."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


# -- field validators: return the normalised value or raise MessageError("field"|"range") ----
def _uint(name: str, v: Any) -> int:
    if v.__class__ is not int:
        raise MessageError("field", f"{name} must be an int, got {type(v).__name__}")
    if not 0 <= v < _I63:
        raise MessageError("range", f"{name} = {v} outside [0, 2^63)")
    return v


def _number(name: str, v: Any) -> float:
    if v.__class__ is float or v.__class__ is int:
        f = float(v)
        if math.isfinite(f):
            return f
        raise MessageError("range", f"{name} must be finite, got {v}")
    raise MessageError("field", f"{name} must be a number, got {type(v).__name__}")


def _bool(name: str, v: Any) -> bool:
    if v.__class__ is not bool:
        raise MessageError("field", f"{name} must be a bool, got {type(v).__name__}")
    return v


def _str(name: str, v: Any) -> str:
    if not isinstance(v, str):
        raise MessageError("field", f"{name} must be a string, got {type(v).__name__}")
    return v


def _bytes(name: str, v: Any) -> bytes:
    if not isinstance(v, bytes):
        raise MessageError("field", f"{name} must be bytes, got {type(v).__name__}")
    return v


def _map(name: str, v: Any) -> dict:
    if not isinstance(v, dict):
        raise MessageError("field", f"{name} must be a map, got {type(v).__name__}")
    return v


def _ints(name: str, v: Any) -> tuple[int, ...]:
    if (v.__class__ is not list and v.__class__ is not tuple) or len(v) > MAX_VECTOR:
        raise MessageError("field", f"{name} must be a list of at most {MAX_VECTOR} ints")
    if not v:
        return ()
    if not all(x.__class__ is int for x in v):
        bad = next(x for x in v if x.__class__ is not int)
        raise MessageError("field", f"{name} must hold ints, got {type(bad).__name__}")
    if min(v) < -_I31 or max(v) >= _I31:
        raise MessageError("range", f"{name} has an element outside the 32-bit range")
    return tuple(v)


def _numbers(name: str, v: Any) -> tuple[float, ...]:
    if not isinstance(v, list | tuple) or len(v) > MAX_VECTOR:
        raise MessageError("field", f"{name} must be a list of at most {MAX_VECTOR} numbers")
    return tuple(_number(name, x) for x in v)


def _optional_action(name: str, v: Any) -> int | None:
    if v is None:
        return None
    if v.__class__ is not int:
        raise MessageError("field", f"{name} must be an int or nil, got {type(v).__name__}")
    if not 0 <= v < 65536:
        raise MessageError("range", f"{name} = {v} outside [0, 65536)")
    return v


def _f(validator, doc: str = ""):
    return field(metadata={"check": validator, "doc": doc})


def _optional(validator, doc: str = ""):
    """A field a sender may leave out (or send as nil): it decodes as None."""
    return field(default=None, metadata={"check": validator, "doc": doc, "optional": True})


def _optional_uint(name: str, v: Any) -> int | None:
    return None if v is None else _uint(name, v)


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
        v = body.get("v")
        if v.__class__ is not int or v != cls.schema_version:
            why = (cls.retired.get(v) or cls.siblings.get(v)) if v.__class__ is int else None
            raise MessageError(
                "version",
                f"{cls.kind}: schema version {v!r}, this build speaks {cls.schema_version}"
                + (f" (version {v} {why})" if why else ""),
            )
        if body.get("kind") != cls.kind:
            raise MessageError("kind", f"expected a {cls.kind} message, got {body.get('kind')!r}")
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


@dataclass(frozen=True)
class Obs(Message):
    """world -> one agent, each tick: what it observes and the outcome of its last action."""

    kind: ClassVar[str] = "obs"
    max_bytes: ClassVar[int] = 16 * 1024
    siblings: ClassVar[dict[int, str]] = {
        2: "carries every replica of a replicated run ([world] replicas > 1: ReplicatedObs)"
    }
    tick: int = _f(_uint, "lockstep tick of the run, from 0, +1 per tick")
    episode: int = _f(_uint, "episode number, from 0")
    step: int = _f(_uint, "step within the episode, from 0")
    observation: tuple[int, ...] = _f(_ints, "the observation vector (world/info gives bounds)")
    reward: float = _f(_number, "this agent's reward for the step into this observation")
    terminated: bool = _f(_bool, "the episode ended here by reaching the goal")
    truncated: bool = _f(_bool, "the episode ended here by its step limit")

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    @staticmethod
    def pack(
        tick: int,
        episode: int,
        step: int,
        observation: tuple[int, ...],
        reward: float,
        terminated: bool,
        truncated: bool,
    ) -> bytes:
        """``Obs(...).encode()`` without building the message (the world's hot path): the
        same bytes, for values the world itself produced (no validation, no size check)."""
        return _packb(
            {"v": 1, "kind": "obs", "tick": tick, "episode": episode, "step": step,
             "observation": observation, "reward": reward, "terminated": terminated,
             "truncated": truncated},
            use_bin_type=True,
        )  # fmt: skip

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Obs:
        body = cls._body(payload)
        get = body.get
        tick, episode, step, obs = get("tick"), get("episode"), get("step"), get("observation")
        reward, terminated, truncated = get("reward"), get("terminated"), get("truncated")
        # the validators' checks, inline: this message arrives every tick
        if (
            tick.__class__ is int
            and episode.__class__ is int
            and step.__class__ is int
            and 0 <= tick < _I63
            and 0 <= episode < _I63
            and 0 <= step < _I63
            and obs.__class__ is list
            and 0 < len(obs) <= MAX_VECTOR
            and all(x.__class__ is int for x in obs)
            and min(obs) >= -_I31
            and max(obs) < _I31
            and (reward.__class__ is float or reward.__class__ is int)
            and math.isfinite(reward)
            and terminated.__class__ is bool
            and truncated.__class__ is bool
        ):
            return cls._fill(
                {
                    "tick": tick,
                    "episode": episode,
                    "step": step,
                    "observation": tuple(obs),
                    "reward": float(reward),
                    "terminated": terminated,
                    "truncated": truncated,
                }
            )
        return cls._from_body(body)  # raises with the precise reason


@dataclass(frozen=True)
class Act(Message):
    """agent -> world: the agent's answer to the observation of ``tick``."""

    kind: ClassVar[str] = "act"
    max_bytes: ClassVar[int] = 1024
    siblings: ClassVar[dict[int, str]] = {
        2: "answers every replica of a replicated run ([world] replicas > 1: ReplicatedAct)"
    }
    tick: int = _f(_uint, "the tick of the observation this answers")
    action: int | None = _f(_optional_action, "action index; nil acknowledges an episode end")
    saved: int | None = _optional(
        _optional_uint,
        "optional: episodes done at the newest checkpoint this agent has on disk (written "
        "since its start or last rollback); absent: every checkpoint it acknowledged",
    )

    @staticmethod
    def pack(tick: int, action: int | None, saved: int | None) -> bytes:
        """``Act(tick, action, saved).encode()`` without building the message (an agent's
        hot path): the same bytes, for values the agent itself produced."""
        if saved is None:
            return _packb({"v": 1, "kind": "act", "tick": tick, "action": action})
        return _packb({"v": 1, "kind": "act", "tick": tick, "action": action, "saved": saved})

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Act:
        body = cls._body(payload)
        tick, action, saved = body.get("tick"), body.get("action", 0.5), body.get("saved")
        if (
            tick.__class__ is int
            and 0 <= tick < _I63
            and (action is None or (action.__class__ is int and 0 <= action < 65536))
            and (saved is None or (saved.__class__ is int and 0 <= saved < _I63))
        ):
            return cls._fill({"tick": tick, "action": action, "saved": saved})
        return cls._from_body(body)  # raises with the precise reason

    @classmethod
    def decode_for(cls, payload: bytes, n_actions: int) -> Act:
        """Decode and check the action against the world's action space."""
        msg = cls.decode(payload)
        if msg.action is not None and msg.action >= n_actions:
            raise MessageError("range", f"action {msg.action} outside 0..{n_actions - 1}")
        return msg


# -- replicated worlds ([world] replicas = R > 1): one message per agent and tick ---------------
MAX_REPLICAS = 1024


def _replica_list(name: str, v: Any) -> list:
    if v.__class__ is not list or not 1 <= len(v) <= MAX_REPLICAS:
        raise MessageError("field", f"{name} must be a list of 1-{MAX_REPLICAS} entries")
    return v


def _optional_uints(name: str, v: Any) -> tuple[int | None, ...]:
    return tuple(None if x is None else _uint(name, x) for x in _replica_list(name, v))


def _uints(name: str, v: Any) -> tuple[int, ...]:
    return tuple(_uint(name, x) for x in _replica_list(name, v))


def _int_vectors(name: str, v: Any) -> tuple[tuple[int, ...], ...]:
    return tuple(_ints(name, x) for x in _replica_list(name, v))


def _replica_numbers(name: str, v: Any) -> tuple[float, ...]:
    return tuple(_number(name, x) for x in _replica_list(name, v))


def _bools(name: str, v: Any) -> tuple[bool, ...]:
    return tuple(_bool(name, x) for x in _replica_list(name, v))


def _optional_actions(name: str, v: Any) -> tuple[int | None, ...]:
    return tuple(_optional_action(name, x) for x in _replica_list(name, v))


def _same_lengths(kind: str, values: dict, names: tuple[str, ...]) -> None:
    n = len(values[names[0]])
    if any(len(values[k]) != n for k in names):
        raise MessageError("field", f"{kind}: {', '.join(names)} must have one entry per replica")


@dataclass(frozen=True)
class ReplicatedObs(Message):
    """world -> one agent, each tick of a replicated run: its observation in every replica
    (``obs`` version 2; version 1 is the single-world :class:`Obs`).  Entry r of each list
    is replica r; a replica with ``episode`` nil runs no episode this tick (it waits for a
    checkpoint, or the run's last episodes): its ``observation`` is [] and it is answered nil."""

    kind: ClassVar[str] = "obs"
    max_bytes: ClassVar[int] = 1024 * 1024
    schema_version: ClassVar[int] = 2
    tick: int = _f(_uint, "lockstep tick of the run, from 0, +1 per tick")
    episode: tuple[int | None, ...] = _f(_optional_uints, "per replica: its episode, nil: idle")
    step: tuple[int, ...] = _f(_uints, "per replica: step within its episode")
    observation: tuple[tuple[int, ...], ...] = _f(_int_vectors, "per replica: the observation")
    reward: tuple[float, ...] = _f(_replica_numbers, "per replica: reward of the step into it")
    terminated: tuple[bool, ...] = _f(_bools, "per replica: its episode ended at the goal")
    truncated: tuple[bool, ...] = _f(_bools, "per replica: its episode hit the step limit")

    _LISTS: ClassVar[tuple[str, ...]] = (
        "episode", "step", "observation", "reward", "terminated", "truncated",
    )  # fmt: skip

    @property
    def replicas(self) -> int:
        return len(self.episode)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> ReplicatedObs:
        body = cls._body(payload)
        get = body.get
        tick, episode, step, obs = get("tick"), get("episode"), get("step"), get("observation")
        reward, terminated, truncated = get("reward"), get("terminated"), get("truncated")
        # the validators' checks, inline: this message arrives every tick
        if (
            tick.__class__ is int
            and 0 <= tick < _I63
            and episode.__class__ is list
            and 0 < (n := len(episode)) <= MAX_REPLICAS
            and step.__class__ is list
            and obs.__class__ is list
            and reward.__class__ is list
            and terminated.__class__ is list
            and truncated.__class__ is list
            and len(step) == n == len(obs) == len(reward) == len(terminated) == len(truncated)
            and all(e is None or (e.__class__ is int and 0 <= e < _I63) for e in episode)
            and all(s.__class__ is int and 0 <= s < _I63 for s in step)
            and all(
                o.__class__ is list
                and len(o) <= MAX_VECTOR
                and all(x.__class__ is int and -_I31 <= x < _I31 for x in o)
                for o in obs
            )
            and all(
                (x.__class__ is float or x.__class__ is int) and math.isfinite(x) for x in reward
            )
            and all(x.__class__ is bool for x in terminated)
            and all(x.__class__ is bool for x in truncated)
        ):
            return cls._fill(
                {
                    "tick": tick,
                    "episode": tuple(episode),
                    "step": tuple(step),
                    "observation": tuple(map(tuple, obs)),
                    "reward": tuple(map(float, reward)),
                    "terminated": tuple(terminated),
                    "truncated": tuple(truncated),
                }
            )
        return cls._from_body(body)  # raises with the precise reason

    @classmethod
    def _from_body(cls, body: dict) -> ReplicatedObs:
        msg = super()._from_body(body)
        _same_lengths(cls.kind, msg.__dict__, cls._LISTS)
        return msg


@dataclass(frozen=True)
class ReplicatedAct(Message):
    """agent -> world, each tick of a replicated run: its action in every replica (``act``
    version 2; version 1 is :class:`Act`); nil where the replica's episode ended at this
    tick or the replica is idle."""

    kind: ClassVar[str] = "act"
    max_bytes: ClassVar[int] = 64 * 1024
    schema_version: ClassVar[int] = 2
    tick: int = _f(_uint, "the tick of the observation this answers")
    action: tuple[int | None, ...] = _f(_optional_actions, "per replica: action index or nil")
    saved: int | None = _optional(_optional_uint, "as in act version 1")

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> ReplicatedAct:
        body = cls._body(payload)
        tick, action, saved = body.get("tick"), body.get("action"), body.get("saved")
        if (
            tick.__class__ is int
            and 0 <= tick < _I63
            and action.__class__ is list
            and 0 < len(action) <= MAX_REPLICAS
            and all(a is None or (a.__class__ is int and 0 <= a < 65536) for a in action)
            and (saved is None or (saved.__class__ is int and 0 <= saved < _I63))
        ):
            return cls._fill({"tick": tick, "action": tuple(action), "saved": saved})
        return cls._from_body(body)  # raises with the precise reason

    @classmethod
    def decode_for(cls, payload: bytes, n_actions: int, replicas: int) -> ReplicatedAct:
        """Decode and check against the world's action space and replica count."""
        msg = cls.decode(payload)
        _check_actions(msg.action, n_actions, replicas, "replicas")
        return msg


@dataclass(frozen=True)
class WorldState(Message):
    """world -> viewers, each tick (never blocks the tick).  Version 2: any world."""

    kind: ClassVar[str] = "state"
    max_bytes: ClassVar[int] = 64 * 1024
    schema_version: ClassVar[int] = 2
    retired: ClassVar[dict[int, str]] = {
        1: "was the grid-only state with a `target` cell; since version 2 the world's "
        "`frame` map carries what a viewer draws, and `world` names the world kind"
    }
    tick: int = _f(_uint)
    episode: int = _f(_uint)
    step: int = _f(_uint)
    world: str = _f(_str, "world kind (grid, arena): how to read frame")
    observation: tuple[int, ...] = _f(_ints, "the joint observation (world/scene's state_space)")
    rewards: tuple[float, ...] = _f(_numbers, "per-agent reward of the step into this state")
    terminated: bool = _f(_bool, "a terminal state: delivered, or (arena) a collision")
    truncated: bool = _f(_bool, "the step limit ended the episode")
    frame: dict = _f(_map, "the world's dynamic state for viewers (README: per world kind)")


@dataclass(frozen=True)
class EpisodeEnd(Message):
    """world -> anyone: the summary of a finished episode; ``final`` on the run's last."""

    kind: ClassVar[str] = "episode"
    max_bytes: ClassVar[int] = 16 * 1024
    episode: int = _f(_uint)
    steps: int = _f(_uint)
    returns: tuple[float, ...] = _f(_numbers, "per-agent return")
    delivered: bool = _f(_bool)
    tick: int = _f(_uint, "the tick that ended the episode")
    final: bool = _f(_bool, "the last episode of the run")
    replica: int | None = _optional(_optional_uint, "replicated runs: the replica that played it")


@dataclass(frozen=True)
class SnapshotMsg(Message):
    """agent -> anyone: a learner snapshot (learner.snapshot format) of one agent."""

    kind: ClassVar[str] = "snapshot"
    max_bytes: ClassVar[int] = 256 * 1024 * 1024
    agent: int = _f(_uint)
    episode: int = _f(_uint, "episodes the learner had finished when the snapshot was taken")
    snapshot_version: int = _f(_uint, "1 for the agent's first snapshot of the run, +1 each")
    data: bytes = _f(_bytes, "learner snapshot bytes (learner/snapshot.py format)")


def _space(name: str, v: Any) -> dict:
    d = _map(name, v)
    low = _ints(f"{name}.low", d.get("low"))
    high = _ints(f"{name}.high", d.get("high"))
    if len(low) != len(high) or not low or any(lo > hi for lo, hi in zip(low, high, strict=True)):
        raise MessageError("range", f"{name}: low and high must be equal-length, low <= high")
    return {"low": list(low), "high": list(high)}


def _action_space(name: str, v: Any) -> dict:
    d = _map(name, v)
    n = _uint(f"{name}.n", d.get("n"))
    if not 2 <= n < 65536:
        raise MessageError("range", f"{name}.n = {n} outside [2, 65536)")
    names = d.get("names", [])
    if not isinstance(names, list) or not all(isinstance(s, str) for s in names):
        raise MessageError("field", f"{name}.names must be a list of strings")
    return {"n": n, "names": names}


def _agent_ids(name: str, v: Any) -> tuple[int, ...]:
    ids = _ints(name, v)
    if not ids or any(i < 0 for i in ids) or len(set(ids)) != len(ids):
        raise MessageError("range", f"{name} must be distinct non-negative ids")
    return ids


def _optional_announcement(name: str, v: Any) -> dict | None:
    """``info.evaluation`` (see :func:`_announcement`, with the evaluation's messages)."""
    return None if v is None else _announcement(name, v)


@dataclass(frozen=True)
class WorldInfo(Message):
    """Reply of the ``world/info`` queryable: what an agent needs to join the run."""

    kind: ClassVar[str] = "info"
    max_bytes: ClassVar[int] = 1024 * 1024
    run: str = _f(_str)
    world: str = _f(_str, "world kind, e.g. grid")
    spec: dict = _f(_map, "the resolved run spec (TOML tables as maps)")
    spec_digest: str = _f(_str, "content hash of the resolved spec")
    agents: tuple[int, ...] = _f(_agent_ids, "ids of the agents the world waits for")
    observation_space: dict = _f(_space, "{low: [...], high: [...]}, inclusive bounds")
    action_space: dict = _f(_action_space, "{n: int, names: [...]}")
    episodes: int = _f(_uint, "episodes in the run")
    max_steps: int = _f(_uint, "step limit of an episode")
    replicas: int | None = _optional(
        _optional_uint, "copies of the task the world steps each tick (absent: 1; obs/act v2)"
    )
    evaluation: dict | None = _optional(  # noqa: RUF009 (a field spec, as _f)
        _optional_announcement, "the evaluation after training (absent: none); agents stay"
    )


# -- the approximator service ------------------------------------------------------------------
MAX_BATCH = 1024  # states in one approximator/act query
APPROX_METHODS = ("kernel", "mlp")


def _one_of(name: str, v: Any, allowed: tuple[str, ...]) -> str:
    s = _str(name, v)
    if s not in allowed:
        raise MessageError("range", f"{name} {s!r} is not one of {list(allowed)}")
    return s


def _some_of(name: str, v: Any, allowed: tuple[str, ...]) -> tuple[str, ...]:
    """A list of 1 to len(allowed) distinct names of ``allowed``."""
    if v.__class__ is not list or not 1 <= len(v) <= len(allowed):
        raise MessageError("field", f"{name} must be a list of 1-{len(allowed)} methods")
    out = tuple(_one_of(name, m, allowed) for m in v)
    if len(set(out)) != len(out):
        raise MessageError("range", f"{name} names a method twice")
    return out


def _method(name: str, v: Any) -> str:
    return _one_of(name, v, APPROX_METHODS)


def _methods(name: str, v: Any) -> tuple[str, ...]:
    return _some_of(name, v, APPROX_METHODS)


def _options(name: str, v: Any) -> dict:
    d = _map(name, v)
    for k, o in d.items():
        _method(f"{name} key", k)
        _map(f"{name}.{k}", o)
    return d


def _states(name: str, v: Any) -> tuple[tuple[int, ...], ...]:
    if v.__class__ is not list or not v:
        raise MessageError("field", f"{name} must be a non-empty list of states")
    if len(v) > MAX_BATCH:
        raise MessageError("oversized", f"{name}: {len(v)} states, at most {MAX_BATCH} a query")
    rows = tuple(_ints(f"{name}[{i}]", row) for i, row in enumerate(v))
    if len({len(r) for r in rows}) != 1 or not rows[0]:
        raise MessageError("field", f"{name}: every state must have the same non-zero width")
    return rows


def _int_rows(name: str, v: Any) -> tuple[tuple[int, ...], ...]:
    if v.__class__ is not list or len(v) > MAX_BATCH:
        raise MessageError("field", f"{name} must be a list of at most {MAX_BATCH} rows")
    return tuple(_ints(f"{name}[{i}]", row) for i, row in enumerate(v))


def _maps(name: str, v: Any) -> tuple[dict, ...]:
    if v.__class__ is not list or len(v) > 64:
        raise MessageError("field", f"{name} must be a list of at most 64 maps")
    return tuple(_map(name, m) for m in v)


@dataclass(frozen=True)
class FitRequest(Message):
    """client -> ``approximator/fit``: fit these methods on the latest snapshots."""

    kind: ClassVar[str] = "fit"
    max_bytes: ClassVar[int] = 64 * 1024
    methods: tuple[str, ...] = _f(_methods, "methods to fit: kernel, mlp")
    options: dict = _f(_options, "per method, its options (README); {} for the defaults")


@dataclass(frozen=True)
class FitResult(Message):
    """Reply of ``approximator/fit``: one entry per fitted method."""

    kind: ClassVar[str] = "fitted"
    max_bytes: ClassVar[int] = 1024 * 1024
    models: tuple[dict, ...] = _f(
        _maps, "per method: method, version, samples, accuracy, seconds, options"
    )
    snapshots: dict = _f(_map, "agent id (as a string) -> episodes of the snapshot used")


@dataclass(frozen=True)
class ActRequest(Message):
    """client -> ``approximator/act``: a batch of states (observation vectors) and a method."""

    kind: ClassVar[str] = "act_query"
    max_bytes: ClassVar[int] = 512 * 1024
    states: tuple[tuple[int, ...], ...] = _f(_states, f"1-{MAX_BATCH} observation vectors")
    method: str = _f(_method, "kernel or mlp")


@dataclass(frozen=True)
class ActResult(Message):
    """Reply of ``approximator/act``: one action per agent per state."""

    kind: ClassVar[str] = "act_result"
    max_bytes: ClassVar[int] = 1024 * 1024
    method: str = _f(_method)
    version: int = _f(_uint, "version of the model that answered (1, 2, ... per method)")
    agents: tuple[int, ...] = _f(_agent_ids, "agent ids, the order of each row of actions")
    actions: tuple[tuple[int, ...], ...] = _f(_int_rows, "per state, one action per agent")
    distance: tuple[float, ...] = _f(_numbers, "per state, distance to the nearest training state")


@dataclass(frozen=True)
class Answer(Message):
    """service -> ``approximator/answers`` after each answered act query (for viewers)."""

    kind: ClassVar[str] = "answer"
    max_bytes: ClassVar[int] = 1024 * 1024
    method: str = _f(_method)
    version: int = _f(_uint)
    states: tuple[tuple[int, ...], ...] = _f(_int_rows)
    actions: tuple[tuple[int, ...], ...] = _f(_int_rows)
    latency_us: float = _f(_number, "from the query's arrival to its reply")


@dataclass(frozen=True)
class ErrorReply(Message):
    """An error reply (``reply_err``) of a queryable: why the request was refused."""

    kind: ClassVar[str] = "error"
    max_bytes: ClassVar[int] = 16 * 1024
    reason: str = _f(
        _str, "malformed, oversized, version, kind, field, range, width, no-model, ..."
    )
    message: str = _f(_str, "what is wrong, for people")


@dataclass(frozen=True)
class Rollback(Message):
    """world -> agent (the payload of a query on ``agent/<id>/control``): go back to the
    consistent checkpoint taken when ``episode`` episodes were done; its first tick is
    ``tick``.  Episode 0 is the start of the run (a fresh learner)."""

    kind: ClassVar[str] = "rollback"
    max_bytes: ClassVar[int] = 1024
    generation: int = _f(_uint, "the world's rollback counter, +1 per rollback")
    episode: int = _f(_uint, "episodes done at the checkpoint (a multiple of snapshots.every)")
    tick: int = _f(_uint, "the tick of the checkpoint's first observation")


@dataclass(frozen=True)
class RolledBack(Message):
    """agent -> world (the reply to a :class:`Rollback`): the agent now stands at the
    checkpoint and expects ``tick`` next."""

    kind: ClassVar[str] = "rolled-back"
    max_bytes: ClassVar[int] = 1024
    agent: int = _f(_uint)
    generation: int = _f(_uint)
    episode: int = _f(_uint)
    tick: int = _f(_uint)


@dataclass(frozen=True)
class Scene(Message):
    """Reply of the ``world/scene`` queryable: the static picture of the run's world, for
    viewers (walls, obstacles, regions, sizes; README: per world kind)."""

    kind: ClassVar[str] = "scene"
    max_bytes: ClassVar[int] = 1024 * 1024
    run: str = _f(_str)
    world: str = _f(_str, "world kind (grid, arena)")
    agents: tuple[int, ...] = _f(_agent_ids, "ids of the run's agents")
    state_space: dict = _f(_space, "bounds of world/state's joint observation, inclusive")
    scene: dict = _f(_map, "the world's static description")


HISTORY_PAGE = 1000
"""Most episode summaries in one ``history`` reply; ask again with ``since`` for more."""


def _check_actions(actions: tuple, n_actions: int, count: int, of: str) -> None:
    """One action (or None: idle) per replica or lane, each in the world's action space."""
    if len(actions) != count:
        raise MessageError("field", f"{len(actions)} actions for {count} {of}")
    for a in actions:
        if a is not None and a >= n_actions:
            raise MessageError("range", f"action {a} outside 0..{n_actions - 1}")


M = TypeVar("M", bound=Message)


def _inner_messages(name: str, items: list, cls: type[M]) -> list[M]:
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


def _episodes(name: str, v: Any) -> tuple[EpisodeEnd, ...]:
    if v.__class__ is not list or len(v) > HISTORY_PAGE:
        raise MessageError("field", f"{name} must be a list of at most {HISTORY_PAGE} maps")
    out = _inner_messages(name, v, EpisodeEnd)
    episodes = [e.episode for e in out]
    if any(b != a + 1 for a, b in itertools.pairwise(episodes)):
        raise MessageError("range", f"{name}: episodes must be consecutive")
    return tuple(out)


@dataclass(frozen=True)
class History(Message):
    """Reply of the ``world/history`` queryable: what an observer that attaches mid-run needs
    to catch up, the summaries of the episodes so far (the picture of the world is
    ``world/scene``'s).  Also published on ``world/history`` after each episode, holding just
    that one, while anything subscribes.

    Selector parameter ``since=<episode>`` (default 0): the reply holds the summaries of
    episodes ``first, first + 1, ...`` (at most :data:`HISTORY_PAGE`), where ``first`` is
    ``since``, or the oldest episode the world still holds if that is later (the world keeps
    a bounded number, see ``retained_from``).  Ask again from ``first + len(records)`` while
    that is below ``finished``."""

    kind: ClassVar[str] = "history"
    max_bytes: ClassVar[int] = 8 * 1024 * 1024
    agents: tuple[int, ...] = _f(_agent_ids, "ids of the run's agents")
    episodes: int = _f(_uint, "episodes in the run")
    finished: int = _f(_uint, "episodes finished so far")
    tick: int = _f(_uint, "the world's tick when it answered")
    retained_from: int = _f(_uint, "oldest episode the world still holds")
    first: int = _f(_uint, "episode number of records[0]")
    records: tuple[EpisodeEnd, ...] = _f(_episodes, "episode messages, in order")

    def __post_init__(self) -> None:
        if self.records and self.records[0].episode != self.first:
            raise ValueError("records[0] must be episode `first`")

    @classmethod
    def _from_body(cls, body: dict) -> History:
        msg = super()._from_body(body)
        if msg.records and msg.records[0].episode != msg.first:
            raise MessageError("range", "history: records[0] is not episode `first`")
        if msg.first + len(msg.records) > msg.finished or msg.finished > msg.episodes:
            raise MessageError("range", "history: more episodes than finished, or than the run")
        return msg

    def encode(self) -> bytes:
        return self.pack(
            **{k: v for k, v in self.__dict__.items() if k != "records"},
            records=[r.encode() for r in self.records],
        )

    @classmethod
    def pack(cls, *, records: Sequence[bytes], **fields: Any) -> bytes:
        """Encode with ``records`` given as encoded ``episode`` messages, spliced in as they
        are (the world keeps the bytes it published, so answering costs no re-encoding)."""
        if len(records) > HISTORY_PAGE:
            raise MessageError("oversized", f"{len(records)} records > {HISTORY_PAGE}")
        head = {"v": cls.schema_version, "kind": cls.kind, **fields}
        packer = msgpack.Packer(use_bin_type=True)
        parts = [packer.pack_map_header(len(head) + 1)]
        for k, v in head.items():
            parts += (packer.pack(k), packer.pack(v))
        parts += (packer.pack("records"), packer.pack_array_header(len(records)), *records)
        data = b"".join(parts)
        if len(data) > cls.max_bytes:
            raise MessageError("oversized", f"history of {len(data)} bytes > {cls.max_bytes}")
        return data


STATE_BATCH = 256
"""Most ``state`` messages in one ``states`` batch."""


def _world_states(name: str, v: Any) -> tuple[WorldState, ...]:
    if v.__class__ is not list or not v or len(v) > STATE_BATCH:
        raise MessageError("field", f"{name} must be a list of 1 to {STATE_BATCH} maps")
    return tuple(_inner_messages(name, v, WorldState))


@dataclass(frozen=True)
class StateBatch(Message):
    """world -> viewers on ``world/states``: the ``state`` messages of the last few ticks (at
    most :data:`STATE_BATCH`, or 50 ms of them) in one message.  The same states as
    ``world/state``'s, for observers that draw every tick: one message every 50 ms costs a
    subscriber, the router and the world far less than one per tick."""

    kind: ClassVar[str] = "states"
    max_bytes: ClassVar[int] = 8 * 1024 * 1024
    records: tuple[WorldState, ...] = _f(_world_states, "state messages, in tick order")

    def encode(self) -> bytes:
        return self.pack([r.encode() for r in self.records])

    @classmethod
    def pack(cls, records: Sequence[bytes]) -> bytes:
        """Encode from encoded ``state`` messages, spliced in as they are."""
        if not 0 < len(records) <= STATE_BATCH:
            raise MessageError("oversized", f"{len(records)} states in a batch, 1-{STATE_BATCH}")
        packer = msgpack.Packer(use_bin_type=True)
        head = packer.pack_map_header(3) + packer.pack("v") + packer.pack(cls.schema_version)
        head += packer.pack("kind") + packer.pack(cls.kind) + packer.pack("records")
        return b"".join([head, packer.pack_array_header(len(records)), *records])


# -- the evaluation phase ------------------------------------------------------------------------
EVAL_METHODS = ("qtable", *APPROX_METHODS)
MAX_LANES = MAX_BATCH  # starts played at once: at most one approximator/act batch a tick
ASK_MODES = ("unvisited", "uninformed")


def _eval_method(name: str, v: Any) -> str:
    return _one_of(name, v, EVAL_METHODS)


def _eval_methods(name: str, v: Any) -> tuple[str, ...]:
    return _some_of(name, v, EVAL_METHODS)


def _lanes(name: str, v: Any) -> int:
    n = _uint(name, v)
    if not 1 <= n <= MAX_LANES:
        raise MessageError("range", f"{name} = {n} outside [1, {MAX_LANES}]")
    return n


def _ask_mode(name: str, v: Any) -> str:
    s = _str(name, v)
    if s not in ASK_MODES:
        raise MessageError("range", f"{name} {s!r} is not one of {list(ASK_MODES)}")
    return s


def _query_timeout(name: str, v: Any) -> float:
    t = _number(name, v)
    if not 0 < t <= 60:
        raise MessageError("range", f"{name} = {t} s outside (0, 60]")
    return t


def _announcement(name: str, v: Any) -> dict:
    """``info.evaluation``: what the evaluation after training will be."""
    d = _map(name, v)
    return {
        "starts": _str(f"{name}.starts", d.get("starts")),
        "n_starts": _uint(f"{name}.n_starts", d.get("n_starts")),
        "methods": list(_eval_methods(f"{name}.methods", d.get("methods"))),
        "lanes": _lanes(f"{name}.lanes", d.get("lanes")),
    }


def _lane_list(name: str, v: Any) -> list:
    if v.__class__ is not list or not 1 <= len(v) <= MAX_LANES:
        raise MessageError("field", f"{name} must be a list of 1-{MAX_LANES} entries")
    return v


def _counts(name: str, v: Any) -> dict[str, int]:
    d = _map(name, v)
    if len(d) > 64:
        raise MessageError("field", f"{name} must hold at most 64 reasons")
    return {_str(f"{name} key", k): _uint(f"{name}[{k!r}]", n) for k, n in d.items()}


@dataclass(frozen=True)
class Evaluate(Message):
    """world -> agent (the payload of a query on ``agent/<id>/control``): the run's training
    is over and its evaluation begins.  The agent acts greedily (eq. 26) from its final
    learner, learns nothing, expects ``tick`` next (``eval_obs``) and replies ``evaluating``;
    it asks ``approximator/act`` (each query waiting at most ``timeout``) for the states its
    table does not know (``ask``).  Sent again, with a new generation, when the world
    restarts a pass (an agent rejoined)."""

    kind: ClassVar[str] = "evaluate"
    max_bytes: ClassVar[int] = 4096
    generation: int = _f(_uint, "the world's control counter (shared with rollback), +1 each")
    tick: int = _f(_uint, "the first evaluation tick the agent will be sent")
    starts: str = _f(_str, "the start set's name (the world's evaluation_starts)")
    n_starts: int = _f(_uint, "starts in the set: each is played once per method")
    lanes: int = _f(_lanes, f"starts played at once (entries of each eval_obs), 1-{MAX_LANES}")
    methods: tuple[str, ...] = _f(_eval_methods, "the passes, in order: qtable, kernel, mlp")
    ask: str = _f(_ask_mode, "when to ask the approximator: unvisited or uninformed states")
    escape: bool = _f(_bool, "loop escape (not eq. 26): see `wolfpack eval --escape`")
    timeout: float = _f(_query_timeout, "seconds an approximator/act query may take")


@dataclass(frozen=True)
class Evaluating(Message):
    """agent -> world (the reply to :class:`Evaluate`): ready, acting from a learner of
    ``episodes`` episodes with ``states`` states in its table."""

    kind: ClassVar[str] = "evaluating"
    max_bytes: ClassVar[int] = 1024
    agent: int = _f(_uint)
    generation: int = _f(_uint, "echoed")
    episodes: int = _f(_uint, "episodes the learner it acts from has learned")
    states: int = _f(_uint, "states in its Q-table")


@dataclass(frozen=True)
class EvalObs(Message):
    """world -> one agent, each evaluation tick (on ``agent/<id>/obs``): its observation in
    every lane.  Entry r of each list is lane r; ``start`` nil: the lane is idle this tick
    (``observation`` [], answered nil); ``done``: the lane's episode ended here (answered
    nil)."""

    kind: ClassVar[str] = "eval_obs"
    max_bytes: ClassVar[int] = 1024 * 1024
    tick: int = _f(_uint, "lockstep tick, continuing the run's")
    method: str = _f(_eval_method, "the pass: qtable (the table alone), kernel or mlp")
    start: tuple[int | None, ...] = _f(
        lambda n, v: tuple(None if x is None else _uint(n, x) for x in _lane_list(n, v)),
        "per lane: the index of its start in the set, nil: idle",
    )
    step: tuple[int, ...] = _f(
        lambda n, v: tuple(_uint(n, x) for x in _lane_list(n, v)), "per lane: step, from 0"
    )
    observation: tuple[tuple[int, ...], ...] = _f(
        lambda n, v: tuple(_ints(n, x) for x in _lane_list(n, v)), "per lane: the observation"
    )
    done: tuple[bool, ...] = _f(
        lambda n, v: tuple(_bool(n, x) for x in _lane_list(n, v)),
        "per lane: its episode ended here (delivered or step limit)",
    )

    @property
    def lanes(self) -> int:
        return len(self.start)

    @classmethod
    def _from_body(cls, body: dict) -> EvalObs:
        msg = super()._from_body(body)
        _same_lengths(cls.kind, msg.__dict__, ("start", "step", "observation", "done"))
        for s, o, d in zip(msg.start, msg.observation, msg.done, strict=True):
            if (s is None) != (not o) or (s is None and d):
                raise MessageError("field", f"{cls.kind}: an idle lane has no observation")
        return msg


@dataclass(frozen=True)
class EvalAct(Message):
    """agent -> world, each evaluation tick (on ``agent/<id>/act``): its action in every
    lane (nil where the lane's episode ended at this tick or the lane is idle), and what the
    approximator did for it this tick."""

    kind: ClassVar[str] = "eval_act"
    max_bytes: ClassVar[int] = 64 * 1024
    tick: int = _f(_uint, "the tick of the eval_obs this answers")
    action: tuple[int | None, ...] = _f(
        lambda n, v: tuple(_optional_action(n, x) for x in _lane_list(n, v)),
        "per lane: action index or nil",
    )
    answered: int = _f(_uint, "lanes whose action the approximator gave this tick")
    fallbacks: dict = _f(
        _counts, "reason -> lanes whose query failed this tick (the table answered): timeout, ..."
    )

    @classmethod
    def decode_for(cls, payload: bytes, n_actions: int, lanes: int) -> EvalAct:
        msg = cls.decode(payload)
        _check_actions(msg.action, n_actions, lanes, "lanes")
        return msg


@dataclass(frozen=True)
class EvaluationResult(Message):
    """world -> anyone (on ``world/evaluation``) when the evaluation is over: per method,
    what ``wolfpack eval`` reports (``eval-<starts>.json``).  Agents leave on it.  With
    ``error`` the evaluation could not be done (``methods`` holds what was finished)."""

    kind: ClassVar[str] = "evaluation"
    max_bytes: ClassVar[int] = 1024 * 1024
    run: str = _f(_str)
    starts: str = _f(_str, "the start set")
    n_starts: int = _f(_uint)
    methods: tuple[dict, ...] = _f(
        _maps,
        "per method: method, starts, delivered, success_rate, mean_steps, mean_ratio, "
        "within_2x, approximator_share, fallback_failures (eval-<starts>.json's)",
    )
    ticks: int = _f(_uint, "evaluation ticks")
    seconds: float = _f(_number, "wall-clock seconds of the evaluation")
    error: str | None = _optional(
        lambda n, v: None if v is None else _str(n, v), "why the evaluation failed, if it did"
    )


ALL_MESSAGES: tuple[type[Message], ...] = (
    Obs,
    Act,
    ReplicatedObs,
    ReplicatedAct,
    WorldState,
    EpisodeEnd,
    SnapshotMsg,
    WorldInfo,
    FitRequest,
    FitResult,
    ActRequest,
    ActResult,
    Answer,
    ErrorReply,
    Rollback,
    RolledBack,
    Scene,
    History,
    StateBatch,
    Evaluate,
    Evaluating,
    EvalObs,
    EvalAct,
    EvaluationResult,
)
