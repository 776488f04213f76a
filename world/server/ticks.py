"""The lockstep over the bus, for any schedule (training's ``world.episodes.Lockstep`` or
the evaluation's ``world.evaluation.EvaluationLoop``).

One tick: each agent's ``obs`` (every lane of its :class:`world.lanes.TickViews`) goes
out on ``agent/<id>/obs``, every agent's ``act`` for that tick comes back, the schedule
advances.  The callback that receives a tick's last answer advances the schedule and
publishes the next tick itself, so a tick costs no thread hand-off inside the world
process.  Agents that observe the same (the grid's joint observation, equal rewards) get the
same bytes: each distinct observation is encoded once.  Answers that fail validation,
answer another tick, carry nil in the wrong lanes or come during a rollback are dropped,
logged and counted; a repeated answer is counted as a duplicate.
"""

from __future__ import annotations

import logging
import threading
import time
from array import array
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from operator import is_

from bus.codec import MessageError
from bus.drops import DropCounter
from bus.ticks import Act, Obs
from world.lanes import Schedule

log = logging.getLogger("wolfpack.world")

STALL_SECONDS = 0.005  # a tick slower than this is counted as a stall in the stats


@dataclass
class WorldStats:
    ticks: int = 0
    episodes: int = 0
    resends: int = 0
    duplicates: int = 0
    seconds: float = 0.0
    tick_seconds: array = field(default_factory=lambda: array("d"))
    stalls: int = 0  # ticks slower than STALL_SECONDS
    stall_seconds: float = 0.0
    drops: dict = field(default_factory=dict)
    recoveries: list = field(default_factory=list)
    evaluation: dict = field(default_factory=dict)  # the evaluation phase, if there was one

    def to_dict(self) -> dict:
        lat = sorted(self.tick_seconds)

        def pct(q: float) -> float | None:
            return round(lat[min(len(lat) - 1, int(q * len(lat)))] * 1e6, 1) if lat else None

        return {
            "ticks": self.ticks,
            "episodes": self.episodes,
            "resends": self.resends,
            "duplicates": self.duplicates,
            "seconds": round(self.seconds, 3),
            "ticks_per_second": round(self.ticks / self.seconds, 1) if self.seconds else None,
            "tick_latency_us": {"p50": pct(0.5), "p99": pct(0.99), "max": pct(1.0)},
            "stalls": {
                "over_us": round(STALL_SECONDS * 1e6),
                "count": self.stalls,
                "seconds": round(self.stall_seconds, 3),
            },
            "drops": self.drops,
            "recoveries": self.recoveries,
            **({"evaluation": self.evaluation} if self.evaluation else {}),
        }


_is_nil = partial(is_, None)

Advanced = Callable[[list], None]
"""Called (under the lock) with what ended at a tick the schedule just advanced."""


class TickDriver:
    """Drives a schedule tick by tick with the agents on the bus.  ``lock`` is the world's;
    ``obs_pubs`` the agents' ``agent/<id>/obs`` publishers (BLOCK, express)."""

    def __init__(
        self,
        obs_pubs: dict,
        agent_ids: Sequence[int],
        n_actions: int,
        lock: threading.Lock,
        drops: DropCounter,
        stats: WorldStats,
    ) -> None:
        self.obs_pubs, self.agent_ids, self.n_actions = obs_pubs, list(agent_ids), n_actions
        self.lock, self.drops, self.stats = lock, drops, stats
        self.schedule: Schedule | None = None
        self.tick = -1
        self.paused = False
        self.done = threading.Event()
        self.fatal: BaseException | None = None
        self._nil: tuple[bool, ...] = ()
        self._nils = 0
        self._pending: set[int] = set()
        self._slot = {aid: k for k, aid in enumerate(self.agent_ids)}  # agent -> its entry
        self._actions: list = []  # this tick's answers, in agent order (advance's argument)
        self._reports: dict[int, tuple[int, dict]] = {}
        self._payloads: dict[int, bytes] = {}
        self._pack = Obs.packer()  # a Packer of its own: publish runs under the lock
        self._t_tick = 0.0
        self._timed = False
        self._on_advanced: Advanced = lambda ended: None
        self._on_published: Callable[[object, list], None] | None = None
        self._on_saved: Callable[[int, int], None] | None = None

    def begin(
        self,
        schedule: Schedule,
        on_advanced: Advanced,
        *,
        on_published: Callable[[object, list], None] | None = None,
        on_saved: Callable[[int, int], None] | None = None,
        timed: bool = False,
    ) -> None:
        """Drive ``schedule`` from its current tick (caller holds the lock): publish it;
        ``on_published(schedule, views)`` after each tick goes out (observer feeds),
        ``on_saved(agent, saved)`` for each accepted answer's ``saved``; ``timed``: count
        ticks and their latency in the stats (training)."""
        self.schedule = schedule
        self._on_advanced, self._on_published, self._on_saved = on_advanced, on_published, on_saved
        self._timed = timed
        self.done = threading.Event()
        self.fatal = None
        self.paused = False
        if schedule.finished:
            self.done.set()
        else:
            self.publish()

    def stop(self) -> None:
        """No tick is in play any more (caller holds the lock): answers are dropped."""
        self.schedule = None
        self._pending = set()

    # -- out ---------------------------------------------------------------------------------
    def publish(self) -> None:
        """Send the schedule's current tick to every agent (caller holds the lock)."""
        sched = self.schedule
        views = sched.views()
        self.tick = sched.tick
        self._nil = sched.expected_nil()
        self._nils = self._nil.count(True)  # lanes expected nil (most ticks: none)
        self._pending = set(self.agent_ids)
        self._actions = [None] * len(self.agent_ids)
        self._reports = {}
        payloads, by_view = {}, {}
        pack = self._pack
        for i, v in zip(self.agent_ids, views):  # noqa: B905 (one view an agent, every tick)
            key = (v.observation, v.reward)
            p = by_view.get(key)
            if p is None:
                p = by_view[key] = pack(v.tick, v.episode, v.step, v.observation, v.reward,
                                        v.terminated, v.truncated, v.method)  # fmt: skip
            payloads[i] = p
        self._payloads = payloads
        self._t_tick = time.perf_counter()
        pubs = self.obs_pubs
        for i in self.agent_ids:
            pubs[i].put(payloads[i])
        if self._on_published is not None:
            self._on_published(sched, views)

    def resend(self) -> list[int]:
        """Send the current tick again to the agents that have not answered it (caller holds
        the lock); returns them."""
        late = sorted(self._pending)
        self.stats.resends += len(late)
        for i in late:
            self.obs_pubs[i].put(self._payloads[i])
        return late

    @property
    def tick_started(self) -> float:
        return self._t_tick

    # -- in (zenoh thread) -------------------------------------------------------------------
    def on_act(self, aid: int, payload: bytes) -> None:
        sched = self.schedule
        lanes = len(self._nil)
        try:
            msg = Act.decode_for(payload, self.n_actions, lanes)
        except MessageError as exc:
            self.drops.drop("act", exc.reason, f"agent {aid}: {exc}")
            return
        with self.lock:
            if self.paused:
                self.drops.drop("act", "rollback", f"agent {aid} tick {msg.tick}: rolling back")
            elif sched is None or sched is not self.schedule:
                self.drops.drop("act", "stale-tick", f"agent {aid}: no tick is in play")
            elif msg.tick != self.tick:
                why = "stale-tick" if msg.tick < self.tick else "future-tick"
                self.drops.drop("act", why, f"agent {aid} tick {msg.tick}, world at {self.tick}")
            elif aid not in self._pending:
                self.stats.duplicates += 1
            elif msg.action.count(None) != self._nils or (
                self._nils and tuple(map(_is_nil, msg.action)) != self._nil
            ):
                nil = [r for r, d in enumerate(self._nil) if d]
                self.drops.drop(
                    "act", "protocol", f"agent {aid} tick {msg.tick}: expected nil exactly at "
                    f"lanes {nil}",
                )  # fmt: skip
            elif (msg.answered or msg.fallbacks) and (
                (msg.answered or 0) + sum(msg.failed.values()) > lanes
            ):
                self.drops.drop("act", "range", f"agent {aid}: more answers than lanes")
            else:
                self._actions[self._slot[aid]] = msg.action
                if msg.answered or msg.fallbacks:
                    self._reports[aid] = (msg.answered or 0, msg.fallbacks or {})
                self._pending.discard(aid)
                if msg.saved is not None and self._on_saved is not None:
                    self._on_saved(aid, msg.saved)
                if not self._pending:
                    self._complete()

    def _complete(self) -> None:
        """Every answer is in: advance the schedule, hand on what ended, publish the next
        tick (caller holds the lock; runs on the act callback's thread)."""
        try:
            if self._timed:
                stats = self.stats
                dt = time.perf_counter() - self._t_tick
                stats.tick_seconds.append(dt)
                stats.ticks += 1
                if dt > STALL_SECONDS:
                    stats.stalls += 1
                    stats.stall_seconds += dt
            answered, failures = 0, None
            if self._reports:  # what the approximator did (evaluation)
                failures = Counter()
                for n, f in self._reports.values():
                    answered += n
                    failures.update(f)
            sched = self.schedule
            ended = sched.advance(self._actions, answered, failures)
            if ended:
                self._on_advanced(ended)
            if sched.finished:
                self._pending = set()
                self.done.set()
            else:
                self.publish()
        except Exception as exc:  # a bug or a full disk: end the phase loudly, not silently
            log.exception("the world failed while stepping tick %d", self.tick)
            self.fatal = exc
            self.done.set()
