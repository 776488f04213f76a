"""What the world tells whoever watches or joins its run, never waiting for anyone.

* ``world/info`` and ``world/scene``: queryables (what an agent needs to join; the static
  picture of the world, for viewers).
* ``world/state``: every training tick's state (lane 0), encoded only while something
  subscribes; ``world/states`` carries the same states in batches of 50 ms (one message
  per batch, not per tick), for viewers.
* ``world/episode``: one summary per finished episode (BLOCK: agents leave on the final one).
* ``world/history``: a queryable answering observers that attach mid-run with the episode
  summaries so far (:mod:`world.history`, bounded) and, while something subscribes, each
  new episode (DROP: a stalled observer must not hold up the tick).
* ``world/evaluation``: the evaluation's figures once it is over (agents leave on it).
"""

from __future__ import annotations

import logging
import time

import zenoh

from bus.drops import DropCounter
from bus.keys import Keys
from bus.run import (
    HISTORY_PAGE,
    STATE_BATCH,
    EpisodeEnd,
    History,
    Scene,
    StateBatch,
    WorldInfo,
    WorldState,
)
from world.base import World
from world.episodes import EpisodeSummary
from world.history import DEFAULT_LIMIT, EpisodeHistory

log = logging.getLogger("wolfpack.world")

STATE_BATCH_SECONDS = 0.05
"""world/states: a batch is published once its first state is this old (or it is full)."""
STATE_BATCH_BYTES = 1 << 20
"""... or once its states hold this many bytes (far below ``StateBatch.max_bytes``)."""

_DROP = zenoh.CongestionControl.DROP
_BLOCK = zenoh.CongestionControl.BLOCK


class Feeds:
    """The world's publishers and queryables for observers (caller holds the world's lock
    for :meth:`tick`, :meth:`episode`, :meth:`truncate` and :meth:`flush_states`)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        env: World,
        info: WorldInfo,
        drops: DropCounter,
        history_limit: int = DEFAULT_LIMIT,
    ) -> None:
        self.keys, self.env, self.info, self.drops = keys, env, info, drops
        self.history = EpisodeHistory(history_limit)
        self.history_queries = 0
        self.tick_now = 0  # the world's tick, for history replies
        self._info_bytes = info.encode()
        self._scene_bytes = Scene(
            run=info.run,
            world=env.kind,
            agents=tuple(info.agents),
            state_space=env.state_space.to_dict(),
            scene=env.scene(),
        ).encode()
        self._batch: list[bytes] = []  # encoded states not yet published on world/states
        self._batch_since = 0.0
        self._batch_bytes = 0
        s, k = session, keys
        self._state = s.declare_publisher(k.world_state, congestion_control=_DROP)
        self._state_watched = self._state.matching_status.matching
        self._state.declare_matching_listener(self._on_state_matching)
        self._states = s.declare_publisher(k.world_states, congestion_control=_DROP)
        self._states_watched = self._states.matching_status.matching
        self._states.declare_matching_listener(self._on_states_matching)
        self._episode = s.declare_publisher(k.world_episode, congestion_control=_BLOCK)
        # world/episode is BLOCK, for the agents; observers also get each one on world/history
        self._history = s.declare_publisher(k.world_history, congestion_control=_DROP)
        self._history_watched = self._history.matching_status.matching
        self._history.declare_matching_listener(self._on_history_matching)
        self._evaluation = s.declare_publisher(k.world_evaluation, congestion_control=_BLOCK)
        s.declare_queryable(k.world_info, lambda q: q.reply(k.world_info, self._info_bytes))
        s.declare_queryable(k.world_scene, lambda q: q.reply(k.world_scene, self._scene_bytes))
        s.declare_queryable(k.world_history, self._on_history)

    # -- matching (zenoh threads) ------------------------------------------------------------
    def _on_state_matching(self, status: zenoh.MatchingStatus) -> None:
        self._state_watched = status.matching
        log.info("world/state %s", "has subscribers" if status.matching else "has no subscribers")

    def _on_states_matching(self, status: zenoh.MatchingStatus) -> None:
        self._states_watched = status.matching

    def _on_history_matching(self, status: zenoh.MatchingStatus) -> None:
        self._history_watched = status.matching

    # -- states ------------------------------------------------------------------------------
    def tick(self, loop, views) -> None:
        """A training tick went out: its state (lane 0's, while it plays an episode) on
        world/state and into the world/states batch, for whichever has a subscriber."""
        self.tick_now = loop.tick
        if not (self._state_watched or self._states_watched):
            return
        v = views[0]
        if v.episode[0] is None:
            return
        state = WorldState.pack(
            v.tick,
            v.episode[0],
            v.step[0],
            self.env.kind,
            loop.observation,
            loop.rewards,
            v.terminated[0],
            v.truncated[0],
            self.env.frame(),
        )
        if self._state_watched:
            self._state.put(state)
        if self._states_watched:
            now = time.perf_counter()
            self._batch.append(state)
            self._batch_bytes += len(state)
            if len(self._batch) == 1:
                self._batch_since = now
            if (
                len(self._batch) >= STATE_BATCH
                or self._batch_bytes >= STATE_BATCH_BYTES
                or now - self._batch_since >= STATE_BATCH_SECONDS
            ):
                self.flush_states()

    def flush_states(self, *, older_than: float | None = None) -> None:
        """Publish the batched states on world/states (with ``older_than``: only if the
        batch's first state is that many seconds old: ticks are slow, do not hold it back)."""
        if not self._batch:
            return
        if older_than is not None and time.perf_counter() - self._batch_since < older_than:
            return
        batch, self._batch, self._batch_bytes = self._batch, [], 0
        self._states.put(StateBatch.pack(batch))

    # -- episodes ----------------------------------------------------------------------------
    def episode(self, summary: EpisodeSummary, done: int, tick: int, final: bool) -> None:
        """A training episode finished (the run's ``done``-th): world/episode, and the
        history (numbered as episodes finish: lanes finish them out of order).  The run's
        final one goes out after the run's last states (a viewer that has its summary has
        its states too, unless they were dropped on the way)."""
        if final:
            self.flush_states()
        msg = EpisodeEnd(
            summary.episode,
            summary.steps,
            summary.returns,
            summary.delivered,
            tick,
            final,
            summary.replica,
        ).encode()
        self._episode.put(msg)
        self.history.append(done - 1, msg)
        if self._history_watched:
            self._history.put(self._history_page(done - 1, [msg], self.history.retained_from, done))

    def truncate(self, episodes: int) -> None:
        """A rollback to the checkpoint after ``episodes`` episodes."""
        self.history.truncate(episodes)

    def evaluation(self, payload: bytes) -> None:
        self._evaluation.put(payload)

    # -- history (queryable thread) ----------------------------------------------------------
    def _on_history(self, query: zenoh.Query) -> None:
        """``world/history?since=N``: up to HISTORY_PAGE episode summaries from N on.  Holds
        only the history's own lock, briefly; the reply is sent with congestion control
        DROP, so a stalled observer cannot hold it up."""
        raw = query.parameters.get("since", "0")
        try:
            since = int(raw)
            if since < 0:
                raise ValueError
        except (TypeError, ValueError):
            self.drops.drop("history", "field", f"since={raw!r}")
            query.reply_err(f"since must be an episode number, got {raw!r}".encode())
            return
        self.history_queries += 1
        payload = self._history_page(*self.history.page(since, HISTORY_PAGE))
        query.reply(self.keys.world_history, payload, congestion_control=_DROP)

    def _history_page(self, first: int, records: list, oldest: int, finished: int) -> bytes:
        return History.pack(
            agents=list(self.info.agents),
            episodes=self.info.episodes,
            finished=finished,
            tick=max(self.tick_now, 0),
            retained_from=oldest,
            first=first,
            records=records,
        )
