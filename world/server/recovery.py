"""Checkpoints and rollback: how a run outlives a lost agent or a restarted world.

Every ``checkpoint_every`` episodes, and at the run's end, there is a checkpoint boundary
(episodes done, next tick).  The world records it (through the run store) once every agent
has reported in an act's ``saved`` that it wrote its own snapshot of that boundary; agents
and world write on threads of their own (:class:`bus.background.Background`), never inside
a tick.  When a lost agent comes back, or when the world starts with ``resume``, the run
rolls back to its newest checkpoint: the world pauses the ticks, asks every agent to roll
back (a ``rollback`` on ``agent/<id>/control``; an older checkpoint if one lacks it),
truncates the episode log and its history, and carries on from the checkpoint's tick.  A
replayed tick carries the same bytes as the first time.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Protocol

from bus.background import Background
from bus.control import Rollback, RolledBack
from world.episodes import EpisodeSummary
from world.server.roster import AgentLost, Roster

log = logging.getLogger("wolfpack.world")


class RunStore(Protocol):
    """What the world leaves in its run directory (injected: ``deploy.nodes`` gives the
    run directory's; the world server does no I/O of its own)."""

    def episode(self, summary: EpisodeSummary) -> None:
        """Append a finished episode to the episode log."""

    def checkpoint(self, episode: int, tick: int) -> None:
        """Record the consistent checkpoint after ``episode`` episodes, first tick ``tick``."""

    def checkpoints(self) -> dict[int, int]:
        """The recorded checkpoints: episodes done -> next tick."""

    def rollback(self, episode: int) -> None:
        """Keep the first ``episode`` episodes of the log only."""

    def recovery(self, event: dict) -> None:
        """Record a recovery (rollback, resume, stall)."""


class Recovery:
    """The checkpoint bookkeeping and the rollback handshake (module docstring).  The
    boundary and ``saved`` methods run under the world's lock; :meth:`roll_back` on the
    world's main thread."""

    def __init__(
        self,
        agent_ids: Sequence[int],
        every: int,
        store: RunStore | None,
        roster: Roster,
        agent_timeout: float,
        on_error: Callable[[BaseException], None],
    ) -> None:
        self.agent_ids = list(agent_ids)
        self.every = every
        self.store = store
        self.roster = roster
        self.agent_timeout = agent_timeout
        self.writer = Background("world checkpoints", on_error)
        self.wanted: str | None = None  # a rollback is due, and why
        # checkpoint boundaries (episodes done, next tick) waiting for every agent's `saved`
        self._unsaved: list[tuple[int, int]] = []
        self._saved = dict.fromkeys(self.agent_ids, 0)

    # -- under the lock ----------------------------------------------------------------------
    def boundary(self, done: int, tick: int, final: bool) -> None:
        """``done`` episodes are finished and the next tick is ``tick``: a checkpoint if
        ``done`` is a multiple of ``checkpoint_every`` or the run's end (resume then goes
        straight to what follows training)."""
        if self.store is not None and self.every and (done % self.every == 0 or final):
            self._unsaved.append((done, tick))
            self._record()

    def saved(self, agent: int, saved: int) -> None:
        """An accepted answer says ``agent`` has the checkpoint of ``saved`` on disk."""
        if saved > self._saved[agent]:
            self._saved[agent] = saved
            self._record()

    def _record(self) -> None:
        """Record (on the writer thread) every boundary that every agent has on disk."""
        if not self._unsaved:
            return
        held = min(self._saved.values())
        while self._unsaved and self._unsaved[0][0] <= held:
            episode, tick = self._unsaved.pop(0)
            self.writer.submit(self.store.checkpoint, episode, tick)

    def reset(self, episode: int) -> None:
        """After a rollback to ``episode``: every agent holds it, nothing newer is pending."""
        self._unsaved = []
        self._saved = dict.fromkeys(self.agent_ids, episode)

    # -- main thread -------------------------------------------------------------------------
    def choose(self) -> tuple[int, int]:
        """Bring every agent back to the newest checkpoint all of them hold; its (episodes
        done, tick).  Raises AgentLost if there is none, not even the start; returns
        (-1, -1) if another agent left and came back meanwhile (roll back again)."""
        self.roster.wait_for_all(self.agent_timeout)
        self.writer.flush()  # the checkpoints recorded so far are on disk
        if self.writer.error is not None:
            raise self.writer.error
        cps = self.store.checkpoints() if self.store is not None else {}
        candidates = sorted({**cps, 0: cps.get(0, 0)}.items(), reverse=True)  # newest first
        for episode, tick in candidates:
            self.roster.generation += 1
            refused: list[int] = []

            def refuse(agent: int, why: str) -> None:
                log.warning("agent %d: %s", agent, why)
                refused.append(agent)  # noqa: B023 (used before the loop moves on)

            done = self.roster.ask(
                Rollback(self.roster.generation, episode, tick),
                RolledBack,
                timeout=self.agent_timeout,
                per_query=1.0,
                refused=refuse,
                interrupted=lambda: self.wanted is not None,
            )
            if not done:
                return -1, -1
            if not refused:
                return episode, tick
            log.warning("agents %s lack the checkpoint of episode %d; trying an older one",
                        refused, episode)  # fmt: skip
        raise AgentLost("no checkpoint that every agent holds, not even the start")

    def event(self, event: dict) -> dict:
        """Record a recovery (times are time.monotonic(), comparable across processes of
        one machine; ``wall`` is the time of day)."""
        event["wall"] = round(time.time(), 3)
        if self.store is not None:
            self.store.recovery(event)
        return event
