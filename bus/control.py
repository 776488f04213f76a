"""Queries the world sends an agent on ``agent/<id>/control``, and their replies: roll back
to a checkpoint (recovery), and take up the evaluation after training."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from bus.codec import (
    MAX_LANES,
    Message,
    MessageError,
    boolean,
    field_of,
    number,
    some_of,
    string,
    uint,
)
from bus.ticks import EVAL_METHODS

ASK_MODES = ("unvisited", "uninformed")
"""When a greedy robot asks the approximator: where its table has no row, or also where the
row is still constant (nothing learned there)."""


def _eval_methods(name: str, v: Any) -> tuple[str, ...]:
    return some_of(name, v, EVAL_METHODS)


def lanes(name: str, v: Any) -> int:
    n = uint(name, v)
    if not 1 <= n <= MAX_LANES:
        raise MessageError("range", f"{name} = {n} outside [1, {MAX_LANES}]")
    return n


def _ask_mode(name: str, v: Any) -> str:
    s = string(name, v)
    if s not in ASK_MODES:
        raise MessageError("range", f"{name} {s!r} is not one of {list(ASK_MODES)}")
    return s


def _query_timeout(name: str, v: Any) -> float:
    t = number(name, v)
    if not 0 < t <= 60:
        raise MessageError("range", f"{name} = {t} s outside (0, 60]")
    return t


@dataclass(frozen=True)
class Rollback(Message):
    """world -> agent (the payload of a query on ``agent/<id>/control``): go back to the
    consistent checkpoint taken when ``episode`` episodes were done; its first tick is
    ``tick``.  Episode 0 is the start of the run (a fresh learner)."""

    kind: ClassVar[str] = "rollback"
    max_bytes: ClassVar[int] = 1024
    generation: int = field_of(uint, "the world's rollback counter, +1 per rollback")
    episode: int = field_of(uint, "episodes done at the checkpoint (a multiple of snapshots.every)")
    tick: int = field_of(uint, "the tick of the checkpoint's first observation")


@dataclass(frozen=True)
class RolledBack(Message):
    """agent -> world (the reply to a :class:`Rollback`): the agent now stands at the
    checkpoint and expects ``tick`` next."""

    kind: ClassVar[str] = "rolled-back"
    max_bytes: ClassVar[int] = 1024
    agent: int = field_of(uint)
    generation: int = field_of(uint)
    episode: int = field_of(uint)
    tick: int = field_of(uint)


@dataclass(frozen=True)
class Evaluate(Message):
    """world -> agent (the payload of a query on ``agent/<id>/control``): the run's training
    is over and its evaluation begins.  The agent acts greedily (eq. 26) from its final
    learner, learns nothing, expects ``tick`` next (an ``obs`` with ``method`` set) and
    replies ``evaluating``; it asks ``approximator/act`` (each query waiting at most
    ``timeout``) for the states its table does not know (``ask``).  Sent again, with a new
    generation, when the world restarts a pass (an agent rejoined)."""

    kind: ClassVar[str] = "evaluate"
    max_bytes: ClassVar[int] = 4096
    generation: int = field_of(uint, "the world's control counter (shared with rollback), +1 each")
    tick: int = field_of(uint, "the first evaluation tick the agent will be sent")
    starts: str = field_of(string, "the start set's name (the world's evaluation_starts)")
    n_starts: int = field_of(uint, "starts in the set: each is played once per method")
    lanes: int = field_of(
        lanes,
        f"starts played at once (the lanes of each evaluation obs), 1-{MAX_LANES}",
    )
    methods: tuple[str, ...] = field_of(_eval_methods, "the passes, in order: qtable, kernel, mlp")
    ask: str = field_of(_ask_mode, "when to ask the approximator: unvisited or uninformed states")
    escape: bool = field_of(boolean, "loop escape (not eq. 26): see `wolfpack eval --escape`")
    timeout: float = field_of(_query_timeout, "seconds an approximator/act query may take")


@dataclass(frozen=True)
class Evaluating(Message):
    """agent -> world (the reply to :class:`Evaluate`): ready, acting from a learner of
    ``episodes`` episodes with ``states`` states in its table."""

    kind: ClassVar[str] = "evaluating"
    max_bytes: ClassVar[int] = 1024
    agent: int = field_of(uint)
    generation: int = field_of(uint, "echoed")
    episodes: int = field_of(uint, "episodes the learner it acts from has learned")
    states: int = field_of(uint, "states in its Q-table")
