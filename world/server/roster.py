"""The world's view of its agents: who is alive (their liveliness tokens), and the control
queries it sends them on ``agent/<id>/control`` (a rollback, the evaluation), each until
every agent has answered."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence

import zenoh

from bus.codec import Message, MessageError
from bus.drops import DropCounter
from bus.keys import Keys
from bus.session import payload_bytes

log = logging.getLogger("wolfpack.world")


class PhaseStopped(RuntimeError):
    """A phase of the run (the evaluation) cannot go on; the message says why."""


class AgentLost(PhaseStopped):
    """An expected agent did not join, or left the run and did not come back in time."""


class Roster:
    """Liveliness of the run's agents and the world's control queries to them.  ``lock`` is
    the world's (the tick state and this share it); ``on_rejoin(agent)`` is called, under
    it, when an agent that was lost announces itself again."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        agent_ids: Sequence[int],
        lock: threading.Lock,
        drops: DropCounter,
    ) -> None:
        self.session, self.keys, self.lock, self.drops = session, keys, lock, drops
        self.agent_ids = list(agent_ids)
        self.alive: set[int] = set()
        self.lost_since: dict[int, float] = {}
        self.lost_at: float | None = None  # the first loss since recovery last looked
        self.changed = threading.Event()
        self.on_rejoin: Callable[[int], None] | None = None
        self.run_over = False  # losses are expected now (agents leave at the end)
        self.generation = 0  # the control counter: +1 per rollback or evaluate

    # -- liveliness (zenoh thread) -----------------------------------------------------------
    def on_token(self, sample: zenoh.Sample) -> None:
        parts = Keys.alive_parts(str(sample.key_expr))
        if parts is None or parts[0] != "agent" or not parts[1].isdigit():
            return
        aid = int(parts[1])
        if aid not in self.agent_ids:
            log.warning("an unexpected agent %d announced itself; it is ignored", aid)
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(aid)
                lost = self.lost_since.pop(aid, None)
                log.info("agent %d is alive", aid)
                if lost is not None and self.on_rejoin is not None:
                    self.on_rejoin(aid)
            else:
                self.alive.discard(aid)
                self.lost_since[aid] = time.monotonic()
                if self.lost_at is None:
                    self.lost_at = self.lost_since[aid]
                if self.run_over:
                    log.info("agent %d left after the end of the run", aid)
                else:
                    log.warning("agent %d left", aid)
        self.changed.set()

    # -- waiting (main thread) ---------------------------------------------------------------
    def wait_for_all(self, timeout: float) -> None:
        """Until every agent is alive; AgentLost naming the missing after ``timeout``."""
        deadline = time.monotonic() + timeout
        log.info("waiting for agents %s on %s", self.agent_ids, self.keys.root)
        while True:
            with self.lock:
                missing = sorted(set(self.agent_ids) - self.alive)
            if not missing:
                log.info("all %d agents are alive; starting", len(self.agent_ids))
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise AgentLost(f"agents {missing} did not join {self.keys.root} within {timeout}s")
            self.changed.wait(min(left, 1.0))
            self.changed.clear()

    def gone(self) -> dict[int, float]:
        """Agents lost now, and for how many seconds."""
        now = time.monotonic()
        with self.lock:
            return {i: now - t for i, t in self.lost_since.items() if i not in self.alive}

    def check(self, timeout: float) -> None:
        """AgentLost if an agent has been gone longer than ``timeout``."""
        for i, for_s in self.gone().items():
            if for_s > timeout:
                raise AgentLost(f"agent {i} left the run and has not come back for {for_s:.0f}s")

    def wait_until_left(self, timeout: float = 10.0) -> None:
        """Agents leave once they saw the run's end; give them the time to."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if not self.alive:
                    return
            self.changed.wait(0.2)
            self.changed.clear()
        log.warning("agents %s still alive %.0fs after the end of the run", self.alive, timeout)

    # -- control queries (main thread) -------------------------------------------------------
    def ask(
        self,
        msg: Message,
        reply: type[Message],
        *,
        timeout: float,
        per_query: float,
        refused: Callable[[int, str], None],
        answered: Callable[[int, Message], None] = lambda agent, ack: None,
        interrupted: Callable[[], bool] = lambda: False,
    ) -> bool:
        """Query every agent's control with ``msg`` until each has answered: with a
        ``reply`` naming it and ``msg``'s generation (``answered(agent, ack)``), or with an
        error reply (``refused(agent, why)``, which may raise).  AgentLost if some have not
        after ``timeout``; False if ``interrupted()`` turned true meanwhile."""
        payload = msg.encode()
        todo = set(self.agent_ids)
        deadline = time.monotonic() + timeout
        what = msg.kind
        while todo:
            if interrupted():
                return False
            if time.monotonic() > deadline:
                raise AgentLost(f"agents {sorted(todo)} did not answer the {what} in time")
            for i in sorted(todo):
                for r in self.session.get(self.keys.control(i), payload=payload,
                                          timeout=per_query):  # fmt: skip
                    if r.ok is None:
                        todo.discard(i)
                        refused(i, payload_bytes(r.err).decode("utf-8", "replace"))
                        continue
                    try:
                        ack = reply.decode(payload_bytes(r.ok))
                    except MessageError as exc:
                        self.drops.drop(reply.kind, exc.reason, exc)
                        continue
                    if (ack.agent, ack.generation) == (i, msg.generation):
                        todo.discard(i)
                        answered(i, ack)
            if todo:
                time.sleep(0.1)
        return True
