"""The agent process: one :class:`agents.robot.Robot` behind the bus.

It is given a robot built exactly as the in-process trainer builds it (``deploy.nodes``
does that from the world's ``world/info``), announces itself with a liveliness token and
then answers every
observation on ``agent/<id>/obs`` with its actions on ``agent/<id>/act``.  A repeated tick is
answered with the same bytes again (the world resends what got no answer); anything else
that is not the next tick, fails validation or lies outside the observation space is
dropped, logged and counted.  Every ``snapshots.every`` episodes, and at the end, the
learner's snapshot is saved (through the injected ``save_snapshot``) and published on
``agent/<id>/snapshot``, which is also a queryable answering with the latest one.  Both are
sent with congestion control DROP: they are for observers (the file is the durable copy), and
a stalled observer must never hold up the tick in which a snapshot is taken.

Those numbered snapshots are the agent's checkpoints.  They are written on a thread of their
own (a write with fsync takes milliseconds; the tick goes on meanwhile), and every ``act``
reports in ``saved`` the newest one on disk, so that the world records a checkpoint only
once every agent holds it.  The world may roll the run back to one (a query on
``agent/<id>/control`` with a ``rollback``): the agent takes the learner of that episode
boundary from the injected ``restore``, expects the checkpoint's tick next and replies
``rolled-back``.

Evaluation (``evaluation``: ``world/info`` announces one): after its last training episode
the agent stays.  The world's ``evaluate`` query on ``agent/<id>/control`` is answered
``evaluating`` once the final snapshot is on disk and published (the approximator fits on
it); from then on every ``obs`` of the evaluation (``method`` set: the pass) is answered
with an ``act``: the greedy action of eq. 26 in every lane (:class:`agents.policy.Greedy`,
learning nothing; or, as the ``evaluate`` says, a sample of pi or epsilon-greedy over it:
:class:`agents.choice.Choosing`, seeded by its ``seed``), where the table does not know the
state the answer of ``approximator/act`` (through the injected ``make_ask``, one query a
tick, at most the ``evaluate``'s timeout), the table's own where that query fails, counted by
reason in the stats.  Training and evaluation ticks, of one lane or many, take the same
path: the policy (:class:`agents.policy.Learning` in training) answers every lane.
Evaluation ticks are handled on the main thread (a query may wait), not in the subscriber's
callback.  The agent leaves on ``world/evaluation``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable

import zenoh

from agents.choice import Choice, Choosing, evaluation_policy
from agents.policy import Ask, Greedy, Learning, lane_states
from agents.robot import Robot
from bus.background import Background
from bus.codec import M, MessageError
from bus.control import Evaluate, Evaluating, Rollback, RolledBack, query_kind
from bus.drops import DropCounter
from bus.keys import Keys
from bus.run import EpisodeEnd, EvaluationResult, SnapshotMsg
from bus.session import payload_bytes
from bus.ticks import Act, Obs
from learner.base import Learner

log = logging.getLogger("wolfpack.agent")

SaveSnapshot = Callable[[int, bytes, "int | None"], object]
Restore = Callable[[int], Learner]
"""The learner as it was after ``episode`` episodes (0: a fresh one); raises if it has none."""
MakeAsk = Callable[[str, float], Ask]
"""This agent's ask of ``approximator/act`` for a method, each query waiting at most the
given seconds (``agents.policy.Ask``)."""
_DROP = zenoh.CongestionControl.DROP


class WorldLost(RuntimeError):
    """The world left the run before it ended and did not come back in time."""


class AgentProcess:
    """Serve ``robot`` to the world of run ``keys`` for ``episodes`` episodes."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        robot: Robot,
        *,
        episodes: int,
        snapshot_every: int,
        save_snapshot: SaveSnapshot,
        world_timeout: float = 30.0,
        restore: Restore | None = None,
        replicas: int = 1,
        evaluation: bool = False,
        make_ask: MakeAsk | None = None,
    ) -> None:
        """``replicas``: the lanes of a training tick (copies of the task the world plays
        at once; ``episodes`` and ``snapshot_every`` count the episodes of every lane).
        ``evaluation``: stay after training for the world's evaluation, asking the
        approximator through ``make_ask`` (None: the table alone)."""
        self.session = session
        self.keys = keys
        self.robot = robot
        self.agent_id = robot.agent_id
        self.save_snapshot = save_snapshot
        self.restore = restore
        self.rollbacks = 0
        self.world_timeout = world_timeout
        self._every = snapshot_every
        self.drops = DropCounter(log)
        self.duplicates = 0
        self.snapshots = 0
        self._lock = threading.Lock()
        self._expected_tick = 0
        self._last_tick = -1
        self._last_reply: bytes | None = None
        self._last_obs: bytes | None = None
        self._pack = Act.packer()  # a Packer of its own: replies are packed under the lock
        self._episode = 0
        self._final_acked = False
        self._latest_snapshot: bytes | None = None
        self._finished = threading.Event()
        self._world_gone_at: float | None = None
        self._fatal: BaseException | None = None
        self._saved = 0  # the newest checkpoint on disk (episodes done); 0: the fresh start
        self._episodes = episodes
        self.replicas = replicas
        self._policy: Learning | Greedy | Choosing = Learning(robot)
        self._writer = Background(f"agent {self.agent_id} snapshots", self._write_failed)
        self._stay = evaluation
        self.make_ask = make_ask
        self._eval_msg: Evaluate | None = None  # the evaluation taken up, if any
        self._eval_queue: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self.eval_stats = {"ticks": 0, "answered": 0, "fallbacks": Counter()}

    # -- callbacks (zenoh threads) -----------------------------------------------------------
    def _on_obs(self, sample: zenoh.Sample) -> None:
        if self._eval_msg is not None:  # the main thread answers evaluation ticks
            self._eval_queue.put(payload_bytes(sample))
            return
        try:
            self._handle(payload_bytes(sample))
        except Exception as exc:  # a bug, not bad input: stop the process loudly
            log.exception("agent %d failed handling an observation", self.agent_id)
            self._fatal = exc
            self._finished.set()

    def _answered_again(self, payload: bytes) -> bool:
        """For the tick answered last (under the lock): the world's resend of the same bytes
        gets the same reply again, a different observation is dropped ("conflict"); True if
        the observation was dealt with here."""
        if self._last_reply is None:
            return False
        if payload != self._last_obs:
            tick = self._last_tick
            self.drops.drop("obs", "conflict", f"a different observation for tick {tick}")
            return True
        self.duplicates += 1
        self._act_pub.put(self._last_reply)
        return True

    def _handle(self, payload: bytes) -> None:
        """One tick: check it, let the policy answer every lane, reply, then what can wait."""
        try:
            msg = Obs.decode(payload)
        except MessageError as exc:
            self.drops.drop("obs", exc.reason, exc)
            return
        ev = self._eval_msg
        if (ev is not None) != (msg.method is not None):
            why = "a training tick during the evaluation" if ev else "an evaluation tick"
            self.drops.drop("obs", "phase", f"tick {msg.tick}: {why}")
            return
        lanes = self.replicas if ev is None else ev.lanes
        if len(msg.episode) != lanes or (ev is not None and msg.method not in ev.methods):
            what = f"{ev.lanes} lanes of {list(ev.methods)}" if ev else f"{lanes} lanes"
            self.drops.drop("obs", "field", f"{msg.lanes} lanes of {msg.method}: expected {what}")
            return
        try:
            states = lane_states(self.robot, msg)
        except ValueError as exc:
            self.drops.drop("obs", "range", exc)
            return
        policy = self._policy
        with self._lock:
            if msg.tick == self._last_tick and self._answered_again(payload):
                return
            if msg.tick != self._expected_tick:
                why = "stale-tick" if msg.tick < self._expected_tick else "unexpected-tick"
                self.drops.drop("obs", why, f"tick {msg.tick}, expected tick {self._expected_tick}")
                return
            self._expected_tick = msg.tick + 1
            if ev is None:  # training: the learner's state is the lock's
                actions, _, _ = policy.decide(msg, states)
                ended = 0
                if True in msg.terminated or True in msg.truncated:  # idle lanes never end
                    ended = sum(t or u for t, u in zip(msg.terminated, msg.truncated, strict=True))
                if ended:
                    policy.after()  # a snapshot may be due: the tick's updates come first
                    for _ in range(ended):
                        self._count_episode()
                if not self._final_acked:
                    self._reply(msg.tick, actions, payload)
                    policy.after()  # after the answer is on its way (see Robot.decide)
                    return
        if ev is None:  # the run's last answer
            self._writer.flush()  # ... once the final snapshot is on disk (its `saved`)
            with self._lock:
                self._reply(msg.tick, actions, payload)
            return
        actions, answered, failures = policy.decide(msg, states)  # an ask may wait
        with self._lock:
            self._reply(msg.tick, actions, payload, answered, failures)
            st = self.eval_stats
            st["ticks"] += 1
            st["answered"] += answered
            st["fallbacks"].update(failures)

    def _reply(self, tick: int, actions, payload: bytes, answered=0, failures=None) -> None:
        """Send (and keep, for resends) the answer to ``tick`` (caller holds the lock).  Its
        ``saved`` is the newest checkpoint on disk: the world records a checkpoint once
        every agent holds it, and the run's last answer waits for the final snapshot, so a
        world that has every last answer knows the run is complete."""
        reply = self._pack(tick, actions, self._saved, answered, failures)
        self._last_tick, self._last_reply, self._last_obs = tick, reply, payload
        self._act_pub.put(reply)

    def _count_episode(self) -> None:
        """One more episode finished (lanes count them as they end)."""
        self._episode += 1
        done = self._episode
        final = done == self._episodes
        if done % self._every == 0 or final:
            self._snapshot(done)  # numbered: the final one is the run's last checkpoint
        if final:
            self._final_acked = True

    def _snapshot(self, numbered_episode: int | None) -> None:
        """Take the learner's snapshot now (caller holds the lock); write and publish it on
        the writer thread."""
        data = self.robot.snapshot()
        episodes = self.robot.learner.episodes
        self._writer.submit(self._write_snapshot, data, numbered_episode, episodes, self.rollbacks)

    def _write_snapshot(self, data: bytes, numbered: int | None, episodes: int, gen: int) -> None:
        """(writer thread) Save, then announce: ``saved`` in the next act, the snapshot on
        ``agent/<id>/snapshot``.  A write that a rollback overtook is not announced."""
        self.save_snapshot(self.agent_id, data, numbered)
        with self._lock:
            if gen != self.rollbacks:
                return
            self.snapshots += 1
            version = self.snapshots
            if numbered is not None:
                self._saved = numbered
        msg = SnapshotMsg(self.agent_id, episodes, version, data).encode()
        self._latest_snapshot = msg
        self._snapshot_pub.put(msg)

    def _write_failed(self, exc: BaseException) -> None:
        log.error("agent %d could not save its snapshot: %s", self.agent_id, exc)
        self._fatal = exc
        self._finished.set()

    def _on_snapshot_query(self, query: zenoh.Query) -> None:
        latest = self._latest_snapshot
        if latest is None:
            query.reply_err(b"no snapshot yet")
        else:
            query.reply(self.keys.snapshot(self.agent_id), latest, congestion_control=_DROP)

    def _on_control(self, query: zenoh.Query) -> None:
        payload = payload_bytes(query)
        if query_kind(payload) == Evaluate.kind:  # of any version: Evaluate.decode says
            self._on_evaluate(query, payload)
            return
        try:
            msg = Rollback.decode(payload)
        except MessageError as exc:
            if exc.reason == "kind":  # not a rollback: the other control query?
                self._on_evaluate(query, payload)
                return
            self.drops.drop("rollback", exc.reason, exc)
            query.reply_err(f"not a rollback: {exc}".encode())
            return
        try:
            self._roll_back(msg)
        except Exception as exc:  # no such checkpoint here, a damaged file: tell the world
            log.warning("agent %d cannot roll back to episode %d: %s", self.agent_id,
                        msg.episode, exc)  # fmt: skip
            query.reply_err(f"agent {self.agent_id}: {exc}".encode())
            return
        reply = RolledBack(self.agent_id, msg.generation, msg.episode, msg.tick)
        query.reply(self.keys.control(self.agent_id), reply.encode())

    def _roll_back(self, msg: Rollback) -> None:
        if self.restore is None:
            raise RuntimeError("this agent keeps no checkpoints")
        learner = self.restore(msg.episode)
        if learner.episodes != msg.episode:
            raise ValueError(f"its checkpoint holds {learner.episodes} episodes, not {msg.episode}")
        self._writer.flush()  # what was queued before the rollback is on disk
        with self._lock:
            self.robot.reset_to(learner)
            self._episode = msg.episode
            self._expected_tick = msg.tick
            self._last_tick, self._last_reply, self._last_obs = -1, None, None
            # the checkpoint after the last episode: training is over (an evaluation may come)
            self._final_acked = msg.episode == self._episodes
            self._policy, self._eval_msg = Learning(self.robot), None  # a new world asks again
            self.snapshots = -(-msg.episode // self._every)
            self._saved = msg.episode  # it holds the checkpoint it just loaded
            self._latest_snapshot = None
            if self.snapshots:
                self._latest_snapshot = SnapshotMsg(
                    self.agent_id, msg.episode, self.snapshots, learner.to_snapshot()
                ).encode()
            self.rollbacks += 1
        log.info("agent %d rolled back to episode %d (tick %d, rollback %d)", self.agent_id,
                 msg.episode, msg.tick, msg.generation)  # fmt: skip

    # -- the evaluation phase ----------------------------------------------------------------
    def _on_evaluate(self, query: zenoh.Query, payload: bytes) -> None:
        try:
            msg = Evaluate.decode(payload)
        except MessageError as exc:
            self.drops.drop("control", exc.reason, exc)
            query.reply_err(f"not a rollback or an evaluate: {exc}".encode())
            return
        if not self._final_acked:
            self.drops.drop("evaluate", "protocol", "training is not over")
            query.reply_err(f"agent {self.agent_id}: its training is not over".encode())
            return
        self._writer.flush()  # the final snapshot is on disk and published: models fit on it
        with self._lock:
            if self._eval_msg is None or self._eval_msg.generation != msg.generation:
                self.robot.ask = msg.ask
                asks = {}
                if self.make_ask is not None:
                    asks = {m: self.make_ask(m, msg.timeout) for m in msg.methods if m != "qtable"}
                self._policy = evaluation_policy(
                    Greedy(self.robot, escape=msg.escape, asks=asks),
                    Choice(msg.policy, msg.epsilon),
                    msg.seed,
                )
                self._expected_tick = msg.tick
                self._last_tick, self._last_reply, self._last_obs = -1, None, None
                self._eval_msg = msg
                log.info(
                    "agent %d: evaluating %s from %d %s starts (%s, ask %s, timeout %g s)",
                    self.agent_id,
                    list(msg.methods),
                    msg.n_starts,
                    msg.starts,
                    Choice(msg.policy, msg.epsilon).label,
                    msg.ask,
                    msg.timeout,
                )
            learner = self.robot.learner
            reply = Evaluating(self.agent_id, msg.generation, learner.episodes, learner.n_states)
        query.reply(self.keys.control(self.agent_id), reply.encode())

    def _decoded(self, cls: type[M], sample: zenoh.Sample) -> M | None:
        """The message ``sample`` carries, or None (dropped and counted under its kind)."""
        try:
            return cls.decode(payload_bytes(sample))
        except MessageError as exc:
            self.drops.drop(cls.kind, exc.reason, exc)
            return None

    def _on_evaluation(self, sample: zenoh.Sample) -> None:
        msg = self._decoded(EvaluationResult, sample)
        if msg is None:
            return
        if msg.error:
            log.warning("agent %d: the evaluation failed: %s", self.agent_id, msg.error)
        self._finished.set()  # the run is over (an agent that joined after training, too)

    def _on_episode(self, sample: zenoh.Sample) -> None:
        msg = self._decoded(EpisodeEnd, sample)
        if msg is not None and msg.final and self._final_acked and not self._stay:
            self._finished.set()

    def _on_world_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._world_gone_at = None
        else:
            self._world_gone_at = time.monotonic()
            if self._final_acked:
                self._finished.set()
            else:
                log.warning("the world left the run")

    # -- main --------------------------------------------------------------------------------
    def run(self) -> dict:
        s, k, i = self.session, self.keys, self.agent_id
        block = zenoh.CongestionControl.BLOCK
        self._act_pub = s.declare_publisher(k.act(i), congestion_control=block, express=True)
        self._snapshot_pub = s.declare_publisher(k.snapshot(i), congestion_control=_DROP)
        s.declare_subscriber(k.obs(i), self._on_obs)
        s.declare_subscriber(k.world_episode, self._on_episode)
        if self._stay:
            s.declare_subscriber(k.world_evaluation, self._on_evaluation)
        s.declare_queryable(k.snapshot(i), self._on_snapshot_query)
        s.declare_queryable(k.control(i), self._on_control)
        s.liveliness().declare_subscriber(k.alive_role("world"), self._on_world_alive)
        token = s.liveliness().declare_token(k.alive("agent", i))
        log.info("agent %d joined %s", i, k.root)
        try:
            while not self._finished.is_set():
                try:
                    payload = self._eval_queue.get(timeout=0.5)
                except queue.Empty:
                    gone = self._world_gone_at
                    if gone is not None and time.monotonic() - gone > self.world_timeout:
                        why = f"the world left {k.root} and has not come back"
                        raise WorldLost(why) from None
                    continue
                self._handle(payload)
            if self._fatal is not None:
                raise self._fatal
            self._writer.close()  # the final snapshot is on disk before the agent leaves
        finally:
            token.undeclare()
        return self.stats()

    def stats(self) -> dict:
        learner = self.robot.learner
        return {
            "agent": self.agent_id,
            "ticks": self._expected_tick,
            "episodes": learner.episodes,
            "states": learner.n_states,
            "snapshots": self.snapshots,
            "duplicates": self.duplicates,
            "rollbacks": self.rollbacks,
            "drops": self.drops.as_dict(),
            **(
                {"evaluation": {**self.eval_stats, "fallbacks": dict(self.eval_stats["fallbacks"])}}
                if self._eval_msg is not None
                else {}
            ),
        }
