"""What a run tells whoever joins or watches it: ``world/info`` (what an agent needs to
join), ``world/scene``, per-tick ``state``s (and their ``states`` batches), ``episode``
summaries, the ``world/history`` pages late observers catch up from, agents' ``snapshot``s,
and the evaluation's results on ``world/evaluation``."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from operator import itemgetter
from typing import Any, ClassVar

import msgpack
import numpy as np

from bus.codec import (
    I31,
    I63,
    MAX_LANES,
    MAX_VECTOR,
    Message,
    MessageError,
    blob,
    boolean,
    field_of,
    inner_messages,
    ints,
    mapping,
    maps,
    number,
    numbers,
    optional_field,
    optional_uint,
    some_of,
    string,
    uint,
)
from bus.ticks import EVAL_METHODS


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
    tick: int = field_of(uint)
    episode: int = field_of(uint)
    step: int = field_of(uint)
    world: str = field_of(string, "world kind (grid, arena): how to read frame")
    observation: tuple[int, ...] = field_of(
        ints, "the joint observation (world/scene's state_space)"
    )
    rewards: tuple[float, ...] = field_of(numbers, "per-agent reward of the step into this state")
    terminated: bool = field_of(boolean, "a terminal state: delivered, or (arena) a collision")
    truncated: bool = field_of(boolean, "the step limit ended the episode")
    frame: dict = field_of(
        mapping, "the world's dynamic state for viewers (README: per world kind)"
    )

    @classmethod
    def pack(
        cls,
        tick: int,
        episode: int,
        step: int,
        world: str,
        observation: Sequence[int],
        rewards: Sequence[float],
        terminated: bool,
        truncated: bool,
        frame: dict,
    ) -> bytes:
        """The bytes of ``WorldState(...).encode()`` without building the message: the
        world encodes one for viewers every tick.  Same map, same field order, same size
        limit (the fields are the world's own, not checked again)."""
        data = _packb(
            {"v": 2, "kind": "state", "tick": tick, "episode": episode, "step": step,
             "world": world, "observation": observation, "rewards": rewards,
             "terminated": terminated, "truncated": truncated, "frame": frame},
            use_bin_type=True,
        )  # fmt: skip
        if len(data) > cls.max_bytes:
            raise MessageError("oversized", f"state message of {len(data)} bytes > {cls.max_bytes}")
        return data


_packb = msgpack.packb


@dataclass(frozen=True)
class EpisodeEnd(Message):
    """world -> anyone: the summary of a finished episode; ``final`` on the run's last."""

    kind: ClassVar[str] = "episode"
    max_bytes: ClassVar[int] = 16 * 1024
    episode: int = field_of(uint)
    steps: int = field_of(uint)
    returns: tuple[float, ...] = field_of(numbers, "per-agent return")
    delivered: bool = field_of(boolean)
    tick: int = field_of(uint, "the tick that ended the episode")
    final: bool = field_of(boolean, "the last episode of the run")
    replica: int | None = optional_field(
        optional_uint, "replicated runs: the replica that played it"
    )


@dataclass(frozen=True)
class SnapshotMsg(Message):
    """agent -> anyone: a learner snapshot (learner.snapshot format) of one agent."""

    kind: ClassVar[str] = "snapshot"
    max_bytes: ClassVar[int] = 256 * 1024 * 1024
    agent: int = field_of(uint)
    episode: int = field_of(uint, "episodes the learner had finished when the snapshot was taken")
    snapshot_version: int = field_of(uint, "1 for the agent's first snapshot of the run, +1 each")
    data: bytes = field_of(blob, "learner snapshot bytes (learner/snapshot.py format)")


def space_of(name: str, v: Any) -> dict:
    d = mapping(name, v)
    low = ints(f"{name}.low", d.get("low"))
    high = ints(f"{name}.high", d.get("high"))
    if len(low) != len(high) or not low or any(lo > hi for lo, hi in zip(low, high, strict=True)):
        raise MessageError("range", f"{name}: low and high must be equal-length, low <= high")
    return {"low": list(low), "high": list(high)}


def action_space_of(name: str, v: Any) -> dict:
    d = mapping(name, v)
    n = uint(f"{name}.n", d.get("n"))
    if not 2 <= n < 65536:
        raise MessageError("range", f"{name}.n = {n} outside [2, 65536)")
    names = d.get("names", [])
    if not isinstance(names, list) or not all(isinstance(s, str) for s in names):
        raise MessageError("field", f"{name}.names must be a list of strings")
    return {"n": n, "names": names}


def agent_ids(name: str, v: Any) -> tuple[int, ...]:
    ids = ints(name, v)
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
    run: str = field_of(string)
    world: str = field_of(string, "world kind, e.g. grid")
    spec: dict = field_of(mapping, "the resolved run spec (TOML tables as maps)")
    spec_digest: str = field_of(string, "content hash of the resolved spec")
    agents: tuple[int, ...] = field_of(agent_ids, "ids of the agents the world waits for")
    observation_space: dict = field_of(space_of, "{low: [...], high: [...]}, inclusive bounds")
    action_space: dict = field_of(action_space_of, "{n: int, names: [...]}")
    episodes: int = field_of(uint, "episodes in the run")
    max_steps: int = field_of(uint, "step limit of an episode")
    replicas: int | None = optional_field(
        optional_uint, "copies of the task the world steps each tick (absent: 1; obs/act v2)"
    )
    evaluation: dict | None = optional_field(
        _optional_announcement, "the evaluation after training (absent: none); agents stay"
    )


def _lanes(name: str, v: Any) -> int:
    n = uint(name, v)
    if not 1 <= n <= MAX_LANES:
        raise MessageError("range", f"{name} = {n} outside [1, {MAX_LANES}]")
    return n


def _eval_methods(name: str, v: Any) -> tuple[str, ...]:
    return some_of(name, v, EVAL_METHODS)


def _announcement(name: str, v: Any) -> dict:
    """``info.evaluation``: what the evaluation after training will be."""
    d = mapping(name, v)
    return {
        "starts": string(f"{name}.starts", d.get("starts")),
        "n_starts": uint(f"{name}.n_starts", d.get("n_starts")),
        "methods": list(_eval_methods(f"{name}.methods", d.get("methods"))),
        "lanes": _lanes(f"{name}.lanes", d.get("lanes")),
    }


@dataclass(frozen=True)
class Scene(Message):
    """Reply of the ``world/scene`` queryable: the static picture of the run's world, for
    viewers (walls, obstacles, regions, sizes; README: per world kind)."""

    kind: ClassVar[str] = "scene"
    max_bytes: ClassVar[int] = 1024 * 1024
    run: str = field_of(string)
    world: str = field_of(string, "world kind (grid, arena)")
    agents: tuple[int, ...] = field_of(agent_ids, "ids of the run's agents")
    state_space: dict = field_of(space_of, "bounds of world/state's joint observation, inclusive")
    scene: dict = field_of(mapping, "the world's static description")


HISTORY_PAGE = 1000
"""Most episode summaries in one ``history`` reply; ask again with ``since`` for more."""


def _episodes(name: str, v: Any) -> tuple[EpisodeEnd, ...]:
    if v.__class__ is not list or len(v) > HISTORY_PAGE:
        raise MessageError("field", f"{name} must be a list of at most {HISTORY_PAGE} maps")
    out = inner_messages(name, v, EpisodeEnd)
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
    agents: tuple[int, ...] = field_of(agent_ids, "ids of the run's agents")
    episodes: int = field_of(uint, "episodes in the run")
    finished: int = field_of(uint, "episodes finished so far")
    tick: int = field_of(uint, "the world's tick when it answered")
    retained_from: int = field_of(uint, "oldest episode the world still holds")
    first: int = field_of(uint, "episode number of records[0]")
    records: tuple[EpisodeEnd, ...] = field_of(_episodes, "episode messages, in order")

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
    return tuple(inner_messages(name, v, WorldState))


@dataclass
class StateColumns:
    """Consecutive ``state`` messages as columns, one row per state (what a viewer draws
    from: numpy arrays, not one object per tick).  Every row has the same world kind and
    as many observation elements and rewards as the others; ``frames`` are the frame maps
    as decoded, for the world's drawing to read."""

    tick: np.ndarray  # (rows,) int64
    episode: np.ndarray  # (rows,) int64
    step: np.ndarray  # (rows,) int64
    world: str
    observation: np.ndarray  # (rows, elements) int64
    rewards: np.ndarray  # (rows, agents) float64
    terminated: np.ndarray  # (rows,) bool
    truncated: np.ndarray  # (rows,) bool
    frames: list = field(repr=False)

    def __len__(self) -> int:
        return len(self.tick)

    def state(self, row: int) -> WorldState:
        """Row ``row`` as a message (equal to the one it was decoded from)."""
        return WorldState._fill({
            "tick": int(self.tick[row]), "episode": int(self.episode[row]),
            "step": int(self.step[row]), "world": self.world,
            "observation": tuple(self.observation[row].tolist()),
            "rewards": tuple(self.rewards[row].tolist()),
            "terminated": bool(self.terminated[row]), "truncated": bool(self.truncated[row]),
            "frame": self.frames[row],
        })  # fmt: skip

    def states(self) -> list[WorldState]:
        return [self.state(r) for r in range(len(self))]

    @classmethod
    def from_states(cls, states: Sequence[WorldState]) -> StateColumns:
        """Columns of ``states`` (at least one; ValueError unless they have one world kind
        and equal numbers of observation elements and of rewards)."""
        b = len(states)
        if not b or len({s.world for s in states}) != 1:
            raise ValueError("columns need at least one state, all of one world kind")
        widths = {(len(s.observation), len(s.rewards)) for s in states}
        if len(widths) != 1:
            raise ValueError("columns need states of equal observation and reward lengths")
        return cls(
            np.array([s.tick for s in states], dtype=np.int64),
            np.array([s.episode for s in states], dtype=np.int64),
            np.array([s.step for s in states], dtype=np.int64),
            states[0].world,
            np.array([s.observation for s in states], dtype=np.int64).reshape(b, -1),
            np.array([s.rewards for s in states], dtype=np.float64).reshape(b, -1),
            np.array([s.terminated for s in states], dtype=bool),
            np.array([s.truncated for s in states], dtype=bool),
            [s.frame for s in states],
        )

    @classmethod
    def concat(cls, parts: Sequence[StateColumns]) -> StateColumns:
        """The rows of ``parts`` in order (ValueError if their kinds or widths differ)."""
        if len(parts) == 1:
            return parts[0]
        first = parts[0]
        same = all(
            p.world == first.world
            and p.observation.shape[1] == first.observation.shape[1]
            and p.rewards.shape[1] == first.rewards.shape[1]
            for p in parts
        )
        if not same:
            raise ValueError("columns of different world kinds or widths")
        cat = np.concatenate
        return cls(
            cat([p.tick for p in parts]), cat([p.episode for p in parts]),
            cat([p.step for p in parts]), first.world, cat([p.observation for p in parts]),
            cat([p.rewards for p in parts]), cat([p.terminated for p in parts]),
            cat([p.truncated for p in parts]), [f for p in parts for f in p.frames],
        )  # fmt: skip


_STATE_FIELDS = tuple(f.name for f in fields(WorldState))


def _types(values) -> set:
    return set(map(type, values))


def _flat(rows: list, width: int | None = None) -> tuple[list, int] | None:
    """The elements of ``rows`` (lists, all of one length: ``width`` if given) in one list,
    with that length; None if they are not lists of one length."""
    if _types(rows) != {list}:
        return None
    widths = set(map(len, rows))
    if len(widths) != 1 or (width is not None and widths != {width}):
        return None
    return list(itertools.chain.from_iterable(rows)), widths.pop()


def _columns_of(records: list) -> StateColumns | None:
    """The columns of a batch's ``state`` maps if every map is a valid version-2 state and
    they fit columns (one world kind, equal widths); None to leave the verdict to the
    per-state reference (``StateBatch.decode``), which says what is wrong, if anything.
    Every check of :class:`WorldState`'s validators, made once per column."""
    b = len(records)
    if _types(records) != {dict}:
        return None
    try:
        v, kind, tick, episode, step, world, obs, rewards, term, trunc, frames = (
            list(map(itemgetter(name), records)) for name in ("v", "kind", *_STATE_FIELDS)
        )
    except KeyError:
        return None  # a field missing
    if _types(v) != {int} or set(v) != {WorldState.schema_version}:
        return None
    if _types(kind) != {str} or set(kind) != {"state"}:
        return None
    ints = []
    for col in (tick, episode, step):
        if _types(col) != {int} or min(col) < 0 or max(col) >= I63:
            return None
        ints.append(np.array(col, dtype=np.int64))
    if _types(world) != {str} or len(set(world)) != 1:
        return None
    if _types(term) != {bool} or _types(trunc) != {bool} or _types(frames) != {dict}:
        return None
    got = _flat(obs)
    if got is None or got[1] > MAX_VECTOR:
        return None
    flat, width = got
    if flat and (_types(flat) != {int} or min(flat) < -I31 or max(flat) >= I31):
        return None
    observation = np.array(flat, dtype=np.int64).reshape(b, width)
    got = _flat(rewards)
    if got is None or got[1] > MAX_VECTOR:
        return None
    flat, width = got
    if flat and not _types(flat) <= {float, int}:
        return None
    try:
        reward = np.array(flat, dtype=np.float64).reshape(b, width)
    except OverflowError:
        return None
    if not np.isfinite(reward).all():
        return None
    return StateColumns(
        *ints, world[0], observation, reward, np.array(term, dtype=bool),
        np.array(trunc, dtype=bool), frames,
    )  # fmt: skip


@dataclass(frozen=True)
class StateBatch(Message):
    """world -> viewers on ``world/states``: the ``state`` messages of the last few ticks (at
    most :data:`STATE_BATCH`, or 50 ms of them) in one message.  The same states as
    ``world/state``'s, for observers that draw every tick: one message every 50 ms costs a
    subscriber, the router and the world far less than one per tick."""

    kind: ClassVar[str] = "states"
    max_bytes: ClassVar[int] = 8 * 1024 * 1024
    records: tuple[WorldState, ...] = field_of(_world_states, "state messages, in tick order")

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

    @classmethod
    def columns(
        cls, payload: bytes | bytearray | memoryview
    ) -> StateColumns | tuple[WorldState, ...]:
        """:meth:`decode` into columns: the same payloads accepted, the same refused (the
        same :class:`MessageError` reason), without one message object and nine validator
        calls per state.  The checks run once per column over the whole batch.  A batch that
        fails any of them, or does not fit columns (states of several world kinds, or of
        unequal widths, valid as they may be), goes through :meth:`decode`, the reference,
        which refuses it saying why, or returns its states: then those, not columns."""
        body = cls._body(payload)  # size, msgpack, map, version, kind
        records = body.get("records")
        if records.__class__ is list and 0 < len(records) <= STATE_BATCH:
            cols = _columns_of(records)
            if cols is not None:
                return cols
        return cls._from_body(body).records  # MessageError saying what is wrong


@dataclass(frozen=True)
class EvaluationResult(Message):
    """world -> anyone (on ``world/evaluation``) when the evaluation is over: per method,
    what ``wolfpack eval`` reports (``eval-<starts>.json``).  Agents leave on it.  With
    ``error`` the evaluation could not be done (``methods`` holds what was finished)."""

    kind: ClassVar[str] = "evaluation"
    max_bytes: ClassVar[int] = 1024 * 1024
    run: str = field_of(string)
    starts: str = field_of(string, "the start set")
    n_starts: int = field_of(uint)
    methods: tuple[dict, ...] = field_of(
        maps,
        "per method: method, starts, delivered, success_rate, mean_steps, mean_ratio, "
        "within_2x, approximator_share, fallback_failures (eval-<starts>.json's)",
    )
    ticks: int = field_of(uint, "evaluation ticks")
    seconds: float = field_of(number, "wall-clock seconds of the evaluation")
    error: str | None = optional_field(
        lambda n, v: None if v is None else string(n, v), "why the evaluation failed, if it did"
    )
