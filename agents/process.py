"""The agent process: one :class:`agents.robot.Robot` behind the bus.

It is given a robot built exactly as the in-process trainer builds it (``deploy.nodes``
does that from the world's ``world/info``), announces itself with a liveliness token and
then answers every
observation on ``agent/<id>/obs`` with an action on ``agent/<id>/act``.  A repeated tick is
answered with the same bytes again (the world resends what got no answer); anything else
that is not the next tick, fails validation or lies outside the observation space is
dropped, logged and counted.  Every ``snapshots.every`` episodes, and at the end, the
learner's snapshot is saved (through the injected ``save_snapshot``) and published on
``agent/<id>/snapshot``, which is also a queryable answering with the latest one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh

from agents.robot import Robot
from bus.drops import DropCounter
from bus.keys import Keys
from bus.messages import Act, EpisodeEnd, MessageError, Obs, SnapshotMsg
from bus.session import payload_bytes

log = logging.getLogger("wolfpack.agent")

SaveSnapshot = Callable[[int, bytes, "int | None"], object]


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
    ) -> None:
        self.session = session
        self.keys = keys
        self.robot = robot
        self.agent_id = robot.agent_id
        self._space = robot.space
        self.save_snapshot = save_snapshot
        self.world_timeout = world_timeout
        self._final_episode = episodes - 1
        self._every = snapshot_every
        self.drops = DropCounter(log)
        self.duplicates = 0
        self.snapshots = 0
        self._lock = threading.Lock()
        self._expected_tick = 0
        self._last_tick = -1
        self._last_reply: bytes | None = None
        self._last_obs: bytes | None = None
        self._episode = 0
        self._final_acked = False
        self._latest_snapshot: bytes | None = None
        self._finished = threading.Event()
        self._world_gone_at: float | None = None
        self._fatal: BaseException | None = None

    # -- callbacks (zenoh threads) -----------------------------------------------------------
    def _on_obs(self, sample: zenoh.Sample) -> None:
        try:
            self._handle_obs(payload_bytes(sample))
        except Exception as exc:  # a bug, not bad input: stop the process loudly
            log.exception("agent %d failed handling an observation", self.agent_id)
            self._fatal = exc
            self._finished.set()

    def _handle_obs(self, payload: bytes) -> None:
        try:
            msg = Obs.decode(payload)
        except MessageError as exc:
            self.drops.drop("obs", exc.reason, exc)
            return
        try:
            state = self._space.index(msg.observation)
        except ValueError as exc:
            self.drops.drop("obs", "range", exc)
            return
        with self._lock:
            if msg.tick == self._last_tick and self._last_reply is not None:
                if payload != self._last_obs:  # not the world's resend of what we answered
                    self.drops.drop(
                        "obs", "conflict", f"a different observation for tick {msg.tick}"
                    )
                    return
                self.duplicates += 1
                self._act_pub.put(self._last_reply)
                return
            if msg.tick != self._expected_tick or msg.episode != self._episode:
                why = "stale-tick" if msg.tick < self._expected_tick else "unexpected-tick"
                self.drops.drop(
                    "obs",
                    why,
                    f"tick {msg.tick} episode {msg.episode}, expected "
                    f"tick {self._expected_tick} episode {self._episode}",
                )
                return
            action = self.robot.decide(state, msg.reward, msg.terminated, msg.truncated)
            if msg.done:
                self._episode_finished(msg.episode)
            reply = Act(msg.tick, action).encode()
            self._last_tick, self._last_reply, self._last_obs = msg.tick, reply, payload
            self._expected_tick = msg.tick + 1
            self._act_pub.put(reply)
            self.robot.learn()  # after the answer is on its way (see Robot.decide)

    def _episode_finished(self, episode: int) -> None:
        self._episode = episode + 1
        done = episode + 1
        final = episode == self._final_episode
        if done % self._every == 0 or final:
            self._snapshot(done if done % self._every == 0 else None)
        if final:
            self._final_acked = True

    def _snapshot(self, numbered_episode: int | None) -> None:
        data = self.robot.snapshot()
        self.save_snapshot(self.agent_id, data, numbered_episode)
        self.snapshots += 1
        msg = SnapshotMsg(self.agent_id, self.robot.learner.episodes, self.snapshots, data).encode()
        self._latest_snapshot = msg
        self._snapshot_pub.put(msg)

    def _on_snapshot_query(self, query: zenoh.Query) -> None:
        latest = self._latest_snapshot
        if latest is None:
            query.reply_err(b"no snapshot yet")
        else:
            query.reply(self.keys.snapshot(self.agent_id), latest)

    def _on_episode(self, sample: zenoh.Sample) -> None:
        try:
            msg = EpisodeEnd.decode(payload_bytes(sample))
        except MessageError as exc:
            self.drops.drop("episode", exc.reason, exc)
            return
        if msg.final and msg.episode == self._final_episode and self._final_acked:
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
        self._snapshot_pub = s.declare_publisher(k.snapshot(i), congestion_control=block)
        s.declare_subscriber(k.obs(i), self._on_obs)
        s.declare_subscriber(k.world_episode, self._on_episode)
        s.declare_queryable(k.snapshot(i), self._on_snapshot_query)
        s.liveliness().declare_subscriber(k.alive_role("world"), self._on_world_alive)
        token = s.liveliness().declare_token(k.alive("agent", i))
        log.info("agent %d joined %s", i, k.root)
        try:
            while not self._finished.wait(0.5):
                gone = self._world_gone_at
                if gone is not None and time.monotonic() - gone > self.world_timeout:
                    raise WorldLost(f"the world left {k.root} and has not come back")
            if self._fatal is not None:
                raise self._fatal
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
            "drops": self.drops.as_dict(),
        }
