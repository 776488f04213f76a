"""The viewer process: one run's bus traffic turned into a Rerun recording, live.

It never slows or changes training.  What it takes from the bus, and how:

* ``world/states`` (the per-tick states, batched every 50 ms: one message, not 20-100, for
  the world, the router and this process to handle), ``world/history``, ``agent/*/snapshot``
  and ``approximator/answers`` are subscribed to: all are published with congestion control
  DROP (a full queue toward this viewer drops them; it never blocks the world, an agent or
  the service).  They land in bounded ring channels (``zenoh.handlers.RingChannel``), so a
  viewer that draws slowly loses the oldest messages instead of queueing without bound or
  holding up Zenoh's receive thread.  What it reads and cannot use is dropped and counted by
  reason (``stats.drops``); what it never read it cannot count as a message (a ring channel
  does not say what it overwrote, nor a router what it dropped on the way), but every tick
  is accounted for: lost states are missed ticks, a lost history page is asked for again,
  and only each agent's newest snapshot is drawn anyway.
* **Every tick drawn or counted missed**: from the world's tick when the viewer attached
  (``from_tick``; 0 for a viewer started before the run's first tick) to the run's last
  (``to_tick``, the tick of its final episode summary), ``ticks + missed`` is the number of
  ticks the world published a state for (every training tick of a one-lane run).  Lost
  states between two drawn ticks count as they are seen, the ones before the first drawn at
  the first draw, the ones after the last drawn at the end: a viewer that is stopped, or
  sees the run end, first waits for the states still in flight, up to :data:`STOP_GRACE`.
* ``world/episode`` and the lockstep's ``agent/*/obs|act`` are **not** subscribed to: they
  are published with BLOCK, and a stopped viewer (SIGSTOP) on their path would back-pressure
  the world through Zenoh's queues.  Episode summaries come on ``world/history`` instead;
  the ``world/history`` queryable fills what this viewer missed: everything before it
  attached, and any episode whose publication was dropped.
* The session is a Zenoh *client* with a short lease (1 s by default): it holds no routes for
  others and a stopped viewer is cut off by its router a second after it stops answering.

The session and the recording are given (I/O injected); all Rerun calls happen on the thread
that calls :meth:`ViewerBridge.run`, through the plain functions of :mod:`viewer.draw`.
"""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
import zenoh

from bus.approximation import Answer
from bus.codec import MessageError
from bus.drops import DropCounter
from bus.keys import Keys
from bus.run import History, Scene, SnapshotMsg, StateBatch, StateColumns, WorldInfo, WorldState
from bus.session import payload_bytes, query_one
from learner.snapshot import SnapshotError
from viewer import draw
from viewer.blueprint import blueprint
from viewer.qtable import QTable
from viewer.worlds import drawing_for
from viewer.worlds.common import value_colormap
from world.spaces import MultiDiscrete

log = logging.getLogger("wolfpack.viewer")

STATE_RING = 256
"""world/states batches buffered between draws (20 a second: about 12 s)."""
SNAPSHOT_RING = 8
STOP_GRACE = 3.0
"""Seconds a viewer that saw the run end (or was stopped after it) waits for the final
ticks, episodes and snapshots still in flight; what has not come by then is counted missed."""
HISTORY_RING = 1024
ANSWER_RING = 1024
SAFETY_POLL = 2.0
"""Seconds between world/history queries when no gap was seen (dropped publications)."""
VALUES_EVERY = 1.0
"""Seconds between redraws of an agent's value map while only its teammates move (a new
Q-table redraws it at once)."""


@dataclass
class ViewerStats:
    ticks: int = 0  # ticks drawn
    missed: int = 0  # ticks from from_tick to to_tick with a state that were not drawn
    first_tick: int | None = None  # the first and last ticks drawn
    last_tick: int | None = None
    from_tick: int | None = None  # the first tick this viewer answers for (its attach)
    to_tick: int | None = None  # the run's last tick with a state, once its end is seen
    episodes: int = 0
    snapshots: int = 0  # snapshots drawn
    snapshots_missed: int = 0  # versions skipped between two drawn snapshots of an agent
    answers: int = 0
    history_queries: int = 0
    history_failures: int = 0
    retained_from: int = 0
    seconds: float = 0.0
    drops: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


class ViewerBridge:
    """Draw run ``keys`` into ``rec`` until the run ends (``exit_at_end``) or ``stop`` is set;
    at the end, wait at most ``grace`` seconds for what is still in flight."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        rec: rr.RecordingStream,
        *,
        ident: str = "0",
        poll: float = SAFETY_POLL,
        draw_every: float = 0.25,
        join_timeout: float = 120.0,
        exit_at_end: bool = True,
        grace: float = STOP_GRACE,
    ) -> None:
        self.session = session
        self.keys = keys
        self.rec = rec
        self.ident = ident
        self.poll = poll
        self.draw_every = draw_every
        self.join_timeout = join_timeout
        self.exit_at_end = exit_at_end
        self.grace = grace
        self.drops = DropCounter(log)
        self.stats = ViewerStats()
        self._results: queue.Queue = queue.Queue()
        self._world_seen = threading.Event()
        self._world_gone = threading.Event()
        self._next_episode = 0
        self._finished = 0
        self._episodes_total: int | None = None
        self._episode_ticks: dict[int, int] = {}
        self._lane0: dict[int, tuple[int, int]] = {}  # replicated runs: lane 0's (tick, steps)
        self._replicated = False
        self._snapshot_versions: dict[int, int] = {}
        self._snapshot_episodes: dict[int, int] = {}  # per agent, of its newest drawn snapshot
        self._gap = threading.Event()
        self._ask_snapshots = threading.Event()  # the run is over: ask for the final ones
        self._learners: dict[int, QTable] = {}
        self._values_at: dict[int, float] = {}
        self._values_drawn: dict[int, tuple] = {}
        self._last_state: WorldState | None = None
        self.drawing = None

    # -- zenoh callbacks ----------------------------------------------------------------------
    def _on_world_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._world_seen.set()
            self._world_gone.clear()
        elif self._world_seen.is_set():
            self._world_gone.set()

    # -- main ---------------------------------------------------------------------------------
    @staticmethod
    def prepare() -> None:
        """What a viewer does before it announces itself (``wolfpack up`` starts the world
        once it has), not in the middle of the run: what its first value map would import
        (matplotlib's colour map; pyarrow imports pandas, when installed, on Rerun's first
        image: over a second of CPU here, without bytecode caches), then everything loaded
        so far moved out of the garbage collector's sight (``gc.freeze``: the modules of
        Rerun, numpy and Zenoh are never garbage, and the full collections that a draw's
        decoded messages trigger would otherwise walk them all each time)."""
        value_colormap()
        rr.Image(np.zeros((1, 1, 3), dtype=np.uint8))
        gc.collect()
        gc.freeze()

    def run(self, stop: threading.Event | None = None) -> ViewerStats:
        stop = stop or threading.Event()
        s, k = self.session, self.keys
        t0 = time.monotonic()
        self.prepare()
        ring = zenoh.handlers.RingChannel
        subs = {
            "state": s.declare_subscriber(k.world_states, ring(STATE_RING)),
            "history": s.declare_subscriber(k.world_history, ring(HISTORY_RING)),
            "snapshot": s.declare_subscriber(k.all_snapshots, ring(SNAPSHOT_RING)),
            "answer": s.declare_subscriber(k.approximator_answers, ring(ANSWER_RING)),
        }
        s.liveliness().declare_subscriber(k.alive_role("world"), self._on_world_alive, history=True)
        token = s.liveliness().declare_token(k.alive("viewer", self.ident))
        log.info("viewer %s watching %s", self.ident, k.root)
        try:
            info = self._wait_for_world(stop)
            if info is None:
                return self.stats
            self._start(info)
            poller = threading.Thread(target=self._poll, args=(stop,), daemon=True)
            poller.start()
            self._loop(stop, subs)
        finally:
            stop.set()
            token.undeclare()
            self.stats.seconds = round(time.monotonic() - t0, 3)
            self.stats.drops = self.drops.as_dict()
            self.rec.flush()
        return self.stats

    def _wait_for_world(self, stop: threading.Event) -> WorldInfo | None:
        """world/info, asked until it answers, ``join_timeout`` passes (TimeoutError) or
        ``stop`` is set (None)."""
        deadline = time.monotonic() + self.join_timeout
        while not stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(
                    f"no valid reply on {self.keys.world_info} within {self.join_timeout:g}s "
                    "(is the run's world up, and --connect right?)"
                )
            try:
                return query_one(self.session, self.keys.world_info, WorldInfo.decode,
                                 timeout=min(1.0, left))  # fmt: skip
            except TimeoutError:
                continue
        return None

    def _start(self, info: WorldInfo) -> None:
        """What the world says about itself: the drawing, the static map, the blueprint."""
        self.info = info
        self.agents = list(info.agents)
        self._episodes_total = info.episodes
        scene = query_one(self.session, self.keys.world_scene, Scene.decode, timeout=10.0)
        self.state_space = MultiDiscrete.from_dict(scene.state_space)
        space = MultiDiscrete.from_dict(info.observation_space)  # what each learner indexes
        self.drawing = drawing_for(scene.world, scene.scene, self.agents, space)
        first = self._history(0)
        if first is None:
            raise TimeoutError(f"no valid reply on {self.keys.world_history}")
        # this viewer subscribed to world/states before it asked: it answers for every tick
        # after the world's tick now (for all of them before the run's first tick)
        self.stats.from_tick = first.tick + 1 if first.tick > 0 or first.finished else 0
        self.rec.send_blueprint(blueprint(self.drawing))
        self.drawing.log_static(self.rec)
        draw.log_series_styles(self.rec, self.agents)
        self._episodes(first)
        if first.first + len(first.records) < first.finished:
            self._gap.set()  # more pages to fetch: the poller does it
        for payload in self._latest_snapshots():  # of each agent, if any yet
            self._snapshot(payload)
        log.info(
            "viewer %s: %s world, agents %s, %d of %d episodes done",
            self.ident, scene.world, self.agents, first.finished, info.episodes,
        )  # fmt: skip

    # -- episodes: polled from world/history ----------------------------------------------------
    def _history(self, since: int) -> History | None:
        self.stats.history_queries += 1
        selector = f"{self.keys.world_history}?since={since}"
        try:
            replies = list(self.session.get(selector, timeout=2.0))
        except Exception as exc:  # the session is closing
            log.debug("history query failed: %s", exc)
            replies = []
        for reply in replies:
            if reply.ok is None:
                self.drops.drop("history", "error-reply", payload_bytes(reply.err)[:200])
                continue
            try:
                return History.decode(payload_bytes(reply.ok))
            except MessageError as exc:
                self.drops.drop("history", exc.reason, exc)
        self.stats.history_failures += 1
        return None

    def _latest_snapshots(self) -> list[bytes]:
        """Each agent's latest snapshot, from its ``agent/<id>/snapshot`` queryable."""
        try:
            replies = list(self.session.get(self.keys.all_snapshots, timeout=2.0))
        except Exception as exc:  # the session is closing
            log.debug("snapshot query failed: %s", exc)
            return []
        return [payload_bytes(r.ok) for r in replies if r.ok is not None]

    def _poll(self, stop: threading.Event) -> None:
        """Poller thread: when the draw loop saw a gap (and every SAFETY_POLL seconds), ask
        world/history for what this viewer has not drawn; once the run is over, ask the
        agents for a final snapshot that did not come (a snapshot is large, and published
        with DROP); hand what comes to the draw loop."""
        while not stop.is_set():
            self._gap.wait(self.poll)
            self._gap.clear()
            if self._ask_snapshots.is_set():
                self._ask_snapshots.clear()
                for payload in self._latest_snapshots():
                    self._results.put(payload)
            since = self._next_episode
            while not stop.is_set() and not self._world_gone.is_set():
                page = self._history(since)
                if page is None:
                    break
                self._results.put(page)
                since = page.first + len(page.records)
                if since >= page.finished or not page.records:
                    break

    def _episodes(self, *pages: History) -> None:
        """Draw the pages' episodes this viewer has not drawn, all at once; a page that
        starts beyond the next episode (publications dropped, or before this viewer
        attached) asks the poller to fill the gap from the queryable instead."""
        n = len(self.agents)
        records = []
        for page in pages:
            self._finished = max(self._finished, page.finished)
            self.stats.retained_from = page.retained_from
            start = max(self._next_episode, page.retained_from)
            if page.first > start:
                self._gap.set()
                continue
            for r in page.records:
                if r.episode < self._next_episode:
                    continue  # already drawn
                if len(r.returns) != n:
                    self.drops.drop(
                        "history", "range", f"episode {r.episode}: {len(r.returns)} returns"
                    )
                    continue
                records.append(r)
                self._next_episode = r.episode + 1
        if not records:
            return
        draw.log_episodes(self.rec, self.agents, records)
        for r in records:
            self._episode_ticks[r.episode] = r.tick
            if r.replica is not None:
                self._replicated = True
                if r.replica == 0:
                    self._lane0[r.episode] = (r.tick, r.steps)
            if r.final:
                self.stats.to_tick = r.tick
                if not self._final_snapshots():  # the agents are about to leave: ask now
                    self._ask_snapshots.set()
                    self._gap.set()
        self.stats.episodes += len(records)

    # -- snapshots: subscribed (DROP) -----------------------------------------------------------
    def _snapshot(self, payload: bytes) -> None:
        try:
            msg = SnapshotMsg.decode(payload)
        except MessageError as exc:
            self.drops.drop("snapshot", exc.reason, exc)
            return
        if msg.agent not in self.agents:
            self.drops.drop("snapshot", "unknown-agent", f"agent {msg.agent}")
            return
        if msg.snapshot_version <= self._snapshot_versions.get(msg.agent, 0):
            return  # already drawn (the query at attach and the publication overlap)
        try:
            learner = QTable(msg.data)
        except SnapshotError as exc:
            self.drops.drop("snapshot", "malformed", f"agent {msg.agent}: {exc}")
            return
        before = self._snapshot_versions.get(msg.agent)
        if before is not None:  # versions count +1 a snapshot: a jump is snapshots lost (DROP)
            self.stats.snapshots_missed += msg.snapshot_version - before - 1
        self._snapshot_versions[msg.agent] = msg.snapshot_version
        self._snapshot_episodes[msg.agent] = msg.episode
        self._learners[msg.agent] = learner
        tick = self._episode_ticks.get(msg.episode - 1)
        draw.log_snapshot(self.rec, msg, learner, tick=tick)
        self.stats.snapshots += 1
        self._refresh_values()

    def _refresh_values(self, *, force: bool = False) -> None:
        """Redraw each agent's value map: at once for a new Q-table, at most every
        VALUES_EVERY seconds while only its teammates (or the target) move."""
        state = self._last_state
        now = time.monotonic()
        for agent, learner in self._learners.items():
            drawn = self._values_drawn.get(agent)
            key = (id(learner), self.drawing.value_context(agent, state))
            if drawn == key:
                continue
            new_table = drawn is None or drawn[0] != key[0]
            if new_table or force or now - self._values_at.get(agent, 0.0) >= VALUES_EVERY:
                self._values_drawn[agent] = key
                self._values_at[agent] = now
                draw.log_values(self.rec, self.drawing, agent, learner, state)

    # -- states: subscribed (DROP), drawn in batches --------------------------------------------
    def _decode_states(self, payload: bytes) -> StateColumns | tuple[WorldState, ...] | None:
        """One world/states batch, as columns (as messages if its states do not fit columns,
        see :meth:`StateBatch.columns`); a batch that does not decode is dropped and counted."""
        try:
            return StateBatch.columns(payload)
        except MessageError as exc:
            self.drops.drop("state", exc.reason, exc)
            return None

    def _check_states(self, parts: list) -> tuple[StateColumns, dict] | None:
        """The states of the batches ``parts`` (in arrival order) to draw, as columns, with
        the drawing's arrays of their frames.  Every check once per column if every state
        passes them all (the usual case); else state by state, as :meth:`_check_state`
        says, each failure dropped and counted with its reason."""
        if all(isinstance(p, StateColumns) for p in parts):
            try:
                cols = StateColumns.concat(parts)
                if self._all_valid(cols):
                    return cols, self.drawing.frame_arrays(cols)
            except ValueError:
                pass  # one of them is not; which, and why, is found state by state
        kept: list[WorldState] = []
        for part in parts:
            for st in part.states() if isinstance(part, StateColumns) else part:
                if self._check_state(st) is None:
                    continue
                if kept and st.tick <= kept[-1].tick:
                    self.drops.drop("state", "stale-tick", f"tick {st.tick}")
                    continue
                kept.append(st)
        if not kept:
            return None
        cols = StateColumns.from_states(kept)
        return cols, self.drawing.frame_arrays(cols)

    def _all_valid(self, cols: StateColumns) -> bool:
        """Whether every row passes :meth:`_check_state`'s checks but the frame's (the
        drawing's ``frame_arrays``), and the ticks increase from the last drawn on."""
        space, obs, ticks = self.state_space, cols.observation, cols.tick
        if obs.shape[1] != len(space.low) or cols.rewards.shape[1] != len(self.agents):
            return False
        if not ((obs >= space.low).all() and (obs <= space.high).all()):
            return False
        if len(ticks) > 1 and not (ticks[1:] > ticks[:-1]).all():
            return False
        last = self.stats.last_tick
        return last is None or int(ticks[0]) > last

    def _check_state(self, st: WorldState) -> WorldState | None:
        """``st`` if it can be drawn, else None, its failure dropped and counted (the
        reference of the checks :meth:`_check_states` makes once per column)."""
        try:
            self.state_space.index(st.observation)
            if len(st.rewards) != len(self.agents):
                raise MessageError("range", f"{len(st.rewards)} rewards")
        except MessageError as exc:
            self.drops.drop("state", exc.reason, exc)
            return None
        except ValueError as exc:
            self.drops.drop("state", "range", exc)
            return None
        try:
            self.drawing.check(st)  # the world's frame, read in one place per world kind
        except ValueError as exc:
            self.drops.drop("state", "frame", exc)
            return None
        last = self.stats.last_tick
        if last is not None and st.tick <= last:
            self.drops.drop("state", "stale-tick", f"tick {st.tick} after {last}")
            return None
        return st

    def _draw_states(self, cols: StateColumns, arrays: dict) -> None:
        st = self.stats
        first, last = int(cols.tick[0]), int(cols.tick[-1])
        missed = last - first + 1 - len(cols)
        if st.last_tick is None:  # the ticks from the attach on that never came
            st.first_tick = first
            if st.from_tick is None or first < st.from_tick:
                st.from_tick = first
            missed += first - st.from_tick
        else:
            missed += first - st.last_tick - 1
        draw.log_states(self.rec, self.drawing, cols, arrays)
        st.ticks += len(cols)
        st.last_tick = last
        self._last_state = cols.state(len(cols) - 1)
        self._refresh_values()
        if missed > 0:
            st.missed += missed
            draw.log_missed(self.rec, st.last_tick, int(cols.episode[-1]), st.missed)

    def _take_states(self, payloads: list[bytes]) -> None:
        """Decode, check and draw the world/states batches that arrived since the last draw."""
        parts = [p for p in map(self._decode_states, payloads) if p is not None]
        checked = self._check_states(parts) if parts else None
        if checked is not None:
            self._draw_states(*checked)

    def _drain(self, subs: dict) -> None:
        """Draw everything the ring channels and the poller hold now."""
        payloads = []
        while (sample := subs["state"].try_recv()) is not None:
            payloads.append(payload_bytes(sample))
        self._take_states(payloads)
        pages = []
        while (sample := subs["history"].try_recv()) is not None:
            try:
                pages.append(History.decode(payload_bytes(sample)))
            except MessageError as exc:
                self.drops.drop("history", exc.reason, exc)
        asked = []  # snapshots the poller asked the agents for
        while True:
            try:
                item = self._results.get_nowait()
            except queue.Empty:
                break
            (pages if isinstance(item, History) else asked).append(item)
        if pages:
            self._episodes(*pages)
        while (sample := subs["snapshot"].try_recv()) is not None:
            self._snapshot(payload_bytes(sample))
        for payload in asked:
            self._snapshot(payload)
        answers = []
        while (sample := subs["answer"].try_recv()) is not None:
            try:
                answers.append(Answer.decode(payload_bytes(sample)))
            except MessageError as exc:
                self.drops.drop("answer", exc.reason, exc)
        if answers:
            draw.log_answers(self.rec, self.drawing, answers, self.stats.answers + 1,
                             self.stats.last_tick)  # fmt: skip
            self.stats.answers += len(answers)

    def _loop(self, stop: threading.Event, subs: dict) -> None:
        end_seen_at, told = None, False
        while True:
            t_draw = time.monotonic()
            self._drain(subs)
            if stop.is_set():
                if self._world_gone.is_set() or self._run_over():
                    self._await_the_end(subs)
                self._end()
                log.info("viewer %s: stopped; %s", self.ident, self._summary())
                return
            over, gone = self._run_over(), self._world_gone.is_set()
            if (over or gone) and end_seen_at is None:
                end_seen_at = time.monotonic()
            # at the end, the final ticks, episodes and snapshots still in flight first
            settled = end_seen_at is not None and (
                (over and self._complete())
                or time.monotonic() - end_seen_at > (self.grace if over else 1.0)
            )
            if settled and self.exit_at_end:
                self._catch_up()
                self._drain(subs)
                self._end()
                why = "the run is over" if over else "the world left"
                log.info("viewer %s: %s; %s", self.ident, why, self._summary())
                return
            if settled and not told:
                told = True
                self._account_end()
                log.info("viewer %s: the run is over (%s); still serving until stopped",
                         self.ident, self._summary())  # fmt: skip
            stop.wait(max(0.0, self.draw_every - (time.monotonic() - t_draw)))

    def _run_over(self) -> bool:
        return self._episodes_total is not None and self._finished >= self._episodes_total

    def _complete(self) -> bool:
        """Whether everything of the run's end is drawn: every episode summary, the states up
        to the last tick that has one, every agent's final snapshot."""
        st = self.stats
        if not self._run_over() or self._next_episode < self._finished or st.to_tick is None:
            return False
        end = self._last_state_tick()
        if end is not None and end >= (st.from_tick or 0) and (st.last_tick or -1) < end:
            return False
        return self._final_snapshots()

    def _final_snapshots(self) -> bool:
        """Whether every agent's snapshot at the run's end is drawn."""
        total = self._episodes_total
        return all(self._snapshot_episodes.get(a) == total for a in self.agents)

    def _last_state_tick(self) -> int | None:
        """The run's last tick with a state on world/states: its final tick, or in a
        replicated run the end of lane 0's last episode (None: not known)."""
        if not self._replicated:
            return self.stats.to_tick
        return max((t for t, _ in self._lane0.values()), default=None)

    def _published(self, lo: int, hi: int) -> int | None:
        """How many ticks from ``lo`` to ``hi`` have a state on world/states: every one in a
        one-lane run; in a replicated run those where lane 0 played an episode (ticks
        ``tick - steps`` to ``tick`` of each of its summaries; None without all of them)."""
        if not self._replicated:
            return max(0, hi - lo + 1)
        if self._next_episode < (self._episodes_total or 0) or self.stats.retained_from:
            return None
        return sum(max(0, min(t, hi) - max(t - n, lo) + 1) for t, n in self._lane0.values())

    def _account_end(self) -> None:
        """The run is over: every tick from ``from_tick`` to ``to_tick`` with a state that was
        not drawn is missed (the ones after the last drawn tick, too)."""
        st = self.stats
        if st.to_tick is None or st.from_tick is None:
            return  # the run's end is not known (the world left without it)
        published = self._published(st.from_tick, st.to_tick)
        if published is None or published - st.ticks == st.missed:
            return
        st.missed = published - st.ticks
        draw.log_missed(self.rec, st.to_tick, self._next_episode - 1, st.missed)

    def _end(self) -> None:
        self._account_end()
        self._refresh_values(force=True)

    def _await_the_end(self, subs: dict) -> None:
        """Stopped once the run has ended (``wolfpack up`` stops its viewer as soon as the
        world and agents exit): let the final states, episodes and snapshots still in flight
        arrive, for at most ``grace`` seconds, so a loaded machine does not cut the recording
        short (what has not come by then is counted missed)."""
        deadline = time.monotonic() + self.grace
        if self._next_episode < self._finished:
            self._catch_up()
        if self._run_over() and not self._final_snapshots():  # agents may still be there
            for payload in self._latest_snapshots():
                self._snapshot(payload)
        while time.monotonic() < deadline and not self._complete():
            time.sleep(0.05)
            self._drain(subs)

    def _catch_up(self) -> None:
        """One last look at world/history, if anything is missing (the world may be gone)."""
        while self._next_episode < self._finished or not self._world_gone.is_set():
            page = self._history(self._next_episode)
            if page is None:
                break
            self._episodes(page)
            if not page.records or self._next_episode >= page.finished:
                break

    def _summary(self) -> str:
        st = self.stats
        return (
            f"{st.ticks} ticks drawn ({st.missed} missed), {st.episodes} episodes, "
            f"{st.snapshots} snapshots, {self.drops.total} dropped"
        )
