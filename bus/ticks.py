"""The lockstep's two messages: ``obs`` (world -> one agent) and ``act`` (its answer).

Every tick carries L **lanes**: independent copies of the task stepped together (L = 1 in a
plain run, the replicas of a replicated run, or the starts an evaluation pass plays at once).
Entry r of every per-lane list is lane r.  Training and evaluation ticks are the same
message; ``method`` tells them apart (absent: training, the agent learns with WoLF-PHC; an
evaluation pass's method: the agent acts greedily, eq. 26, and asks the approximator).

Version 3 replaced three messages: ``obs``/``act`` version 1 (one world) and 2 (replicas),
and the evaluation's ``eval_obs``/``eval_act``; this build refuses them saying so.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any, ClassVar

from msgpack import Packer

from bus.codec import (
    I31,
    I63,
    MAX_LANES,
    MAX_VECTOR,
    Message,
    MessageError,
    boolean,
    check_actions,
    counts,
    field_of,
    ints,
    lanes_of,
    number,
    one_of,
    optional_action,
    optional_field,
    optional_uint,
    same_lengths,
    uint,
)
from bus.codec import (
    _packb as packb,
)

APPROX_METHODS = ("kernel", "mlp")
"""The approximator's methods (``approximator/fit``, ``approximator/act``)."""
EVAL_METHODS = ("qtable", *APPROX_METHODS)
"""An evaluation's passes: the Q-tables alone, then with each approximator."""


def _retired(what: str) -> dict[int, str]:
    """The refusals of a tick message's versions 1 (one world) and 2 (replicas): ``what``
    names what the old version carried (at ``{}``) and what version 3 carries instead."""
    return {
        1: what.format("one world"),
        2: what.format("the replicas of a replicated run"),
    }


def _optional_method(name: str, v: Any) -> str | None:
    return None if v is None else one_of(name, v, EVAL_METHODS)


def _optional_counts(name: str, v: Any) -> dict | None:
    return None if v is None else counts(name, v)


_LISTS = ("episode", "step", "observation", "reward", "terminated", "truncated")


def _obs_packer(packb: Callable[[dict], bytes]) -> Callable[..., bytes]:
    """``Obs.pack`` over ``packb`` (msgpack's ``packb``, or a kept ``Packer``'s ``pack``)."""

    def pack(
        tick: int,
        episode: tuple,
        step: tuple,
        observation: tuple,
        reward: tuple,
        terminated: tuple,
        truncated: tuple,
        method: str | None = None,
    ) -> bytes:
        """``Obs(...).encode()`` without building the message (the world's hot path): the
        same bytes, for values the world itself produced (no validation, no size check)."""
        body = {
            "v": 3, "kind": "obs", "tick": tick, "episode": episode, "step": step,
            "observation": observation, "reward": reward, "terminated": terminated,
            "truncated": truncated,
        }  # fmt: skip
        if method is not None:
            body["method"] = method
        return packb(body)

    return pack


def _act_packer(packb: Callable[[dict], bytes]) -> Callable[..., bytes]:
    """``Act.pack`` over ``packb`` (see :func:`_obs_packer`)."""

    def pack(
        tick: int,
        action: tuple,
        saved: int | None,
        answered: int | None = 0,
        fallbacks: dict | None = None,
    ) -> bytes:
        """``Act(...).encode()`` without building the message (an agent's hot path): the
        same bytes, for values the agent itself produced."""
        body = {"v": 3, "kind": "act", "tick": tick, "action": action}
        if saved is not None:
            body["saved"] = saved
        if answered:
            body["answered"] = answered
        if fallbacks:
            body["fallbacks"] = fallbacks
        return packb(body)

    return pack


@dataclass(frozen=True)
class Obs(Message):
    """world -> one agent, each tick: what it observes in every lane, and the outcome of its
    last action there.  ``episode`` nil: the lane is idle this tick (``observation`` [], not
    ended; answered nil); ``terminated``/``truncated``: the lane's episode ended here
    (answered nil)."""

    kind: ClassVar[str] = "obs"
    max_bytes: ClassVar[int] = 256 * 1024  # 1,024 lanes of the arena's joint observation: ~100 KiB
    schema_version: ClassVar[int] = 3
    retired: ClassVar[dict[int, str]] = _retired(
        "carried {}; since obs version 3 every obs carries a list per lane (one entry for a "
        "plain run) and `method` (absent in training), for training and evaluation alike"
    )
    retired_kinds: ClassVar[dict[str, str]] = {
        "eval_obs": "an evaluation tick is an obs (version 3) with `method` set"
    }
    arrays_as_tuples: ClassVar[bool] = True
    tick: int = field_of(uint, "lockstep tick of the run, from 0, +1 per tick")
    episode: tuple[int | None, ...] = field_of(
        lanes_of(optional_uint),
        "per lane: training, the episode it plays (from 0); evaluation, the index of its "
        "start in the start set; nil: idle",
    )
    step: tuple[int, ...] = field_of(lanes_of(uint), "per lane: step within its episode")
    observation: tuple[tuple[int, ...], ...] = field_of(
        lanes_of(ints), "per lane: the observation vector (world/info gives bounds)"
    )
    reward: tuple[float, ...] = field_of(
        lanes_of(number), "per lane: this agent's reward for the step into it"
    )
    terminated: tuple[bool, ...] = field_of(
        lanes_of(boolean), "per lane: the episode ended here (goal, or the arena's collision)"
    )
    truncated: tuple[bool, ...] = field_of(
        lanes_of(boolean), "per lane: the episode ended here by its step limit"
    )
    method: str | None = optional_field(
        _optional_method, "absent in training; in an evaluation, the pass: qtable, kernel, mlp"
    )

    @property
    def lanes(self) -> int:
        return len(self.episode)

    pack = staticmethod(_obs_packer(partial(packb, use_bin_type=True)))

    @staticmethod
    def packer() -> Callable[..., bytes]:
        """:meth:`pack` with a msgpack ``Packer`` of its own, kept from call to call (not one
        built a message): the same bytes.  For one thread at a time (the owner's lock: the
        world's tick driver keeps one)."""
        return _obs_packer(Packer(use_bin_type=True).pack)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Obs:
        body = cls._body(payload)
        get = body.get
        tick, episode, step, obs = get("tick"), get("episode"), get("step"), get("observation")
        reward, terminated, truncated = get("reward"), get("terminated"), get("truncated")
        method = get("method")
        # the validators' checks, inline (one pass over the lanes): this arrives every tick;
        # msgpack's arrays arrive as tuples (arrays_as_tuples), the fields' own type
        if (
            tick.__class__ is int
            and 0 <= tick < I63
            and episode.__class__ is tuple
            and 0 < (n := len(episode)) <= MAX_LANES
            and step.__class__ is tuple
            and obs.__class__ is tuple
            and reward.__class__ is tuple
            and terminated.__class__ is tuple
            and truncated.__class__ is tuple
            and len(step) == n == len(obs) == len(reward) == len(terminated) == len(truncated)
            and (method is None or method in EVAL_METHODS)
        ):
            # no zip/map/enumerate here: building an iterator costs more than a lane's checks
            floats = True  # every reward arrived a float (a world's own): kept as it is
            r = 0
            for e in episode:
                s, o, w = step[r], obs[r], reward[r]
                t, u = terminated[r], truncated[r]
                r += 1
                if w.__class__ is not float:
                    if w.__class__ is not int:
                        break
                    floats = False
                if not (
                    s.__class__ is int
                    and 0 <= s < I63
                    and o.__class__ is tuple
                    and w - w == 0  # finite (inf - inf and nan - nan are nan)
                    and t.__class__ is bool
                    and u.__class__ is bool
                    and (
                        e.__class__ is int and 0 <= e < I63 and 0 < len(o) <= MAX_VECTOR
                        if e is not None
                        else not (o or t or u)  # an idle lane: no observation, no end
                    )
                ):
                    break
                for x in o:
                    if x.__class__ is not int or not -I31 <= x < I31:
                        break
                else:
                    continue
                break
            else:  # every lane passed
                return cls._fill(
                    {
                        "tick": tick,
                        "episode": episode,
                        "step": step,
                        "observation": obs,
                        "reward": reward if floats else tuple(map(float, reward)),
                        "terminated": terminated,
                        "truncated": truncated,
                        "method": method,
                    }
                )
        return cls._from_body(body)  # raises with the precise reason

    @classmethod
    def _from_body(cls, body: dict) -> Obs:
        msg = super()._from_body(body)
        same_lengths(cls.kind, msg.__dict__, _LISTS)
        for e, o, t, u in zip(
            msg.episode, msg.observation, msg.terminated, msg.truncated, strict=True
        ):
            if (e is None) != (not o) or (e is None and (t or u)):
                raise MessageError(
                    "field", f"{cls.kind}: an idle lane (episode nil) has no observation and "
                    "does not end, and only an idle lane has no observation",
                )  # fmt: skip
        return msg


@dataclass(frozen=True)
class Act(Message):
    """agent -> world: its answer to the obs of ``tick``, one action per lane (nil where the
    lane is idle or its episode ended at this tick)."""

    kind: ClassVar[str] = "act"
    max_bytes: ClassVar[int] = 64 * 1024
    schema_version: ClassVar[int] = 3
    retired: ClassVar[dict[int, str]] = _retired(
        "answered {}; since act version 3 every act carries one action per lane, `saved`, "
        "and in an evaluation `answered` and `fallbacks`"
    )
    retired_kinds: ClassVar[dict[str, str]] = {
        "eval_act": "an evaluation tick is answered by an act (version 3)"
    }
    arrays_as_tuples: ClassVar[bool] = True
    tick: int = field_of(uint, "the tick of the obs this answers")
    action: tuple[int | None, ...] = field_of(
        lanes_of(optional_action), "per lane: action index, or nil"
    )
    saved: int | None = optional_field(
        optional_uint,
        "episodes done at the newest checkpoint this agent has on disk (written since its "
        "start or last rollback)",
    )
    answered: int | None = optional_field(
        optional_uint, "evaluation: lanes whose action the approximator gave this tick"
    )
    fallbacks: dict | None = optional_field(
        _optional_counts,
        "evaluation: reason -> lanes whose query failed this tick (the table answered)",
    )

    pack = staticmethod(_act_packer(packb))

    @staticmethod
    def packer() -> Callable[..., bytes]:
        """:meth:`pack` with a msgpack ``Packer`` of its own (see :meth:`Obs.packer`; an agent
        process keeps one, used under its lock)."""
        return _act_packer(Packer(use_bin_type=True).pack)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Act:
        body = cls._body(payload)
        get = body.get
        tick, action, saved = get("tick"), get("action"), get("saved")
        answered, fallbacks = get("answered"), get("fallbacks")
        if (
            tick.__class__ is int
            and 0 <= tick < I63
            and action.__class__ is tuple
            and 0 < len(action) <= MAX_LANES
            and (saved is None or (saved.__class__ is int and 0 <= saved < I63))
            and (answered is None or (answered.__class__ is int and 0 <= answered < I63))
            and fallbacks is None
        ):
            for a in action:  # inline, not a call: this arrives every tick, from every agent
                if a is not None and (a.__class__ is not int or not 0 <= a < 65536):
                    break
            else:
                return cls._fill(
                    {
                        "tick": tick,
                        "action": action,
                        "saved": saved,
                        "answered": answered,
                        "fallbacks": None,
                    }
                )
        return cls._from_body(body)  # raises with the precise reason

    @classmethod
    def decode_for(cls, payload: bytes, n_actions: int, lanes: int) -> Act:
        """Decode and check against the world's action space and the tick's lanes."""
        msg = cls.decode(payload)
        action = msg.action
        if len(action) == lanes:  # check_actions' checks, inline (every act, every tick)
            for a in action:
                if a is not None and a >= n_actions:
                    break
            else:
                return msg
        check_actions(action, n_actions, lanes)  # raises with the precise reason
        return msg

    @property
    def failed(self) -> dict:
        return self.fallbacks or {}
