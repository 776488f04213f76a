"""The world process: serves a run's worlds to its agents on the bus.

The session and the run store are given (I/O injected); nothing here opens a session or a
file.  :class:`WorldServer` runs the phases of a run, join, training, evaluation (if any),
leave, with a few collaborators that each hold their own state:

* :class:`~world.server.roster.Roster`: who is alive, and the control queries to agents;
* :class:`~world.server.ticks.TickDriver`: the lockstep over the bus, for any schedule;
* :class:`~world.server.feeds.Feeds`: what observers get (state, episodes, history, info);
* :class:`~world.server.recovery.Recovery`: checkpoints and rollback;
* :class:`~world.server.evaluation.EvaluationPhase`: the evaluation after training.

Training is the driver playing a :class:`world.episodes.Lockstep` (the run's lanes:
``worlds``, one or the replicas) while the agents learn; the evaluation is the same driver
playing a :class:`world.evaluation.EvaluationLoop` while they act greedily.  Observations
that get no answer within ``resend_after`` seconds are sent again; agents answer a repeated
tick with the same action, so loss or a slow start never changes a run.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import zenoh

from bus.drops import DropCounter
from bus.keys import Keys
from bus.run import WorldInfo
from bus.session import payload_bytes
from world.base import World
from world.episodes import Lockstep
from world.history import DEFAULT_LIMIT
from world.server.evaluation import Evaluation, EvaluationPhase
from world.server.feeds import STATE_BATCH_SECONDS, Feeds
from world.server.recovery import Recovery, RunStore
from world.server.roster import AgentLost, Roster
from world.server.ticks import TickDriver, WorldStats
from world.shaping import PotentialShaping

__all__ = ["AgentLost", "Evaluation", "RunStore", "Timeouts", "WorldServer", "WorldStats"]

log = logging.getLogger("wolfpack.world")


@dataclass(frozen=True)
class Timeouts:
    """How long the world waits (seconds); ``wolfpack world``'s flags default to these."""

    resend_after: float = 0.25  # before an unanswered observation is sent again
    join: float = 120.0  # for every agent to join
    agent: float = 30.0  # an agent may be gone mid-run before the run fails


class WorldServer:
    """Serve one run of ``info.episodes`` episodes of ``worlds`` (its lanes: one world, or
    the replicas of ``[world] replicas``) to agents ``info.agents``.

    ``store``: where episodes, checkpoints and recoveries go (None: nowhere, no
    checkpoints); ``checkpoint_every``: episodes between checkpoints; ``resume``: roll the
    run back to its newest checkpoint before the first tick; ``evaluation``: the phase after
    training (announced in ``info``); ``shaping``: the training rewards' shaping (the
    run spec's, :class:`world.episodes.Lockstep`)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        worlds: Sequence[World],
        info: WorldInfo,
        *,
        store: RunStore | None = None,
        timeouts: Timeouts = Timeouts(),
        checkpoint_every: int = 0,
        resume: bool = False,
        history_limit: int = DEFAULT_LIMIT,
        evaluation: Evaluation | None = None,
        shaping: PotentialShaping | None = None,
    ) -> None:
        self.session, self.keys, self.info = session, keys, info
        self.shaping = shaping
        self.worlds = list(worlds)
        self.env = self.worlds[0]
        self.agent_ids = list(info.agents)
        self.store, self.timeouts = store, timeouts
        self.checkpoint_every, self._resume = checkpoint_every, resume
        self.history_limit = history_limit
        self.evaluation = evaluation
        self.drops = DropCounter(log)
        self.stats = WorldStats()
        self._lock = threading.Lock()
        self._act_keys = {keys.act(i): i for i in self.agent_ids}
        self.roster = Roster(session, keys, self.agent_ids, self._lock, self.drops)
        self.roster.on_rejoin = self._on_rejoin
        self.recovery = Recovery(self.agent_ids, checkpoint_every, store, self.roster,
                                 timeouts.agent, self._write_failed)  # fmt: skip
        self.driver: TickDriver | None = None
        self.feeds: Feeds | None = None
        self.phase: EvaluationPhase | None = None
        self._started = False  # training's first tick went out
        self._finished = False  # training is over
        self._complete = False  # resumed from the checkpoint of the run's end
        self._next_tick = 0  # the first tick after training
        self._t_run: float | None = None  # when training's first tick went out

    def serving_seconds(self) -> float:
        """Seconds this world has served training so far (all of it once it is over)."""
        if self._finished or self._t_run is None:
            return self.stats.seconds
        return time.perf_counter() - self._t_run

    @property
    def history_queries(self) -> int:
        return self.feeds.history_queries if self.feeds is not None else 0

    # -- callbacks (zenoh threads) -----------------------------------------------------------
    def _on_act(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        aid = self._act_keys.get(key)
        if aid is None:
            self.drops.drop("act", "unknown-agent", key)
            return
        self.driver.on_act(aid, payload_bytes(sample))

    def _on_rejoin(self, aid: int) -> None:
        """An agent that was lost is back (under the lock): a new process knows nothing of
        the ticks since its checkpoint, so training rolls back, and an evaluation stops."""
        if self._started and not self._finished:
            self.recovery.wanted = f"agent {aid} rejoined"
        elif self._finished and self.phase is not None:
            self.phase.abort = f"agent {aid} left and rejoined during the evaluation"

    def _write_failed(self, exc: BaseException) -> None:
        # raised from the main thread as the process's one error line
        log.debug("the world could not record a checkpoint: %s", exc)
        self.driver.fatal = exc
        self.driver.done.set()

    # -- the run -----------------------------------------------------------------------------
    def run(self) -> WorldStats:
        s, k = self.session, self.keys
        block = zenoh.CongestionControl.BLOCK
        obs_pubs = {
            i: s.declare_publisher(k.obs(i), congestion_control=block, express=True)
            for i in self.agent_ids
        }
        self.feeds = Feeds(s, k, self.env, self.info, self.drops, self.history_limit)
        self.driver = TickDriver(obs_pubs, self.agent_ids, self.info.action_space["n"],
                                 self._lock, self.drops, self.stats)  # fmt: skip
        if self.evaluation is not None:
            self.phase = EvaluationPhase(
                self.evaluation, self.driver, self.roster, self.feeds, self.stats,
                run=self.info.run, resend_after=self.timeouts.resend_after,
                agent_timeout=self.timeouts.agent,
            )  # fmt: skip
        s.declare_subscriber(k.all_acts, self._on_act)
        s.liveliness().declare_subscriber(k.alive_role("agent"), self.roster.on_token, history=True)
        token = s.liveliness().declare_token(k.alive("world", 0))
        try:
            self.roster.wait_for_all(self.timeouts.join)
            self._train()
            self.recovery.writer.close()
            if self.phase is not None:
                self.phase.run(self._next_tick)
            self.roster.wait_until_left()
        finally:
            token.undeclare()
            self.stats.drops = self.drops.as_dict()
        return self.stats

    # -- training ----------------------------------------------------------------------------
    def _make_loop(self, episode: int, tick: int) -> Lockstep:
        return Lockstep(self.worlds, self.info.episodes, drain_every=self.checkpoint_every,
                        start_episode=episode, start_tick=tick,
                        shaping=self.shaping)  # fmt: skip

    def _begin(self, loop: Lockstep) -> None:
        """Drive ``loop`` with the learning agents (caller holds the lock)."""
        self.driver.begin(loop, self._ended, on_published=self.feeds.tick,
                          on_saved=self.recovery.saved, timed=True)  # fmt: skip

    def _ended(self, ended) -> None:
        """A training tick advanced (under the lock): what its finished episodes leave."""
        loop = self.driver.schedule
        for summary in ended:
            self.stats.episodes += 1
            done = self.stats.episodes
            final = loop.finished and summary is ended[-1]
            self.recovery.boundary(done, loop.tick, final)
            self.feeds.episode(summary, done, self.driver.tick, final)
            if self.store is not None:
                self.store.episode(summary)
        if loop.finished:
            self._next_tick = loop.tick
            self.feeds.flush_states()

    def _train(self) -> None:
        """Publish tick 0, then let the act callback that completes a tick advance the loop
        and publish the next one (no hand-off to this thread on the hot path).  This thread
        only resends what got no answer, watches the agents, rolls back, and waits for the
        end."""
        driver, recovery, timeouts = self.driver, self.recovery, self.timeouts
        self._t_run = t_run = time.perf_counter()
        self._started = True
        if self._resume:
            recovery.wanted = "resume"
        else:
            with self._lock:
                self._begin(self._make_loop(0, 0))
        seen = -1
        stall: tuple[float, int, list[int]] | None = None  # (first resend, tick, agents)
        while not driver.done.wait(0 if recovery.wanted else timeouts.resend_after):
            self.roster.check(timeouts.agent)
            if recovery.wanted is not None:
                self._roll_back()
                stall = None
                continue
            with self._lock:
                self.feeds.flush_states(older_than=STATE_BATCH_SECONDS)
                if driver.tick != seen:  # progress since the last look
                    seen = driver.tick
                    if stall is not None and time.monotonic() - stall[0] > 1.0:
                        self._recovered({"cause": f"no answer from agents {stall[2]}",
                                         "tick": stall[1], "lost_at": stall[0],
                                         "resumed_at": time.monotonic()})  # fmt: skip
                    stall = None
                    continue
                late = driver.resend()
                if stall is None and late:
                    stall = (time.monotonic() - timeouts.resend_after, driver.tick, late)
                if self.stats.resends <= 3 or self.stats.resends % 100 == 0:
                    log.info("tick %d: no answer yet from %s; sending again", driver.tick, late)
        if driver.fatal is not None:
            raise driver.fatal
        self.stats.seconds = time.perf_counter() - t_run
        self._finished = True
        self.roster.run_over = True

    def _roll_back(self) -> None:
        """Pause, bring every agent back to the newest checkpoint all of them hold, go on
        from its tick (main thread)."""
        driver, recovery = self.driver, self.recovery
        with self._lock:
            cause, recovery.wanted = recovery.wanted, None
            driver.paused = True
            loop = driver.schedule
            from_episode = self.info.episodes if self._complete else (
                loop.episode if loop is not None else None)  # fmt: skip
        t0 = time.monotonic()
        lost_at, self.roster.lost_at = self.roster.lost_at, None
        log.warning("rolling back (%s)", cause)
        episode, tick = recovery.choose()
        with self._lock:
            if episode < 0:  # someone left and came back meanwhile: again
                driver.paused = False
                return
            if self.store is not None:
                self.store.rollback(episode)
            self.feeds.truncate(episode)
            recovery.reset(episode)
            self.stats.episodes = episode
            now = time.monotonic()
            self._recovered({"cause": cause, "from_episode": from_episode, "to_episode": episode,
                             "tick": tick, "lost_at": lost_at, "resumed_at": now,
                             "handshake_s": round(now - t0, 3)})  # fmt: skip
            log.warning("rolled back to episode %d, tick %d (%s)", episode, tick, cause)
            # the checkpoint of the run's end: training is over, on to what follows it
            self._complete = episode == self.info.episodes
            if self._complete:
                driver.stop()
                driver.paused = False
                self._next_tick = tick
                driver.done.set()
            else:
                self._begin(self._make_loop(episode, tick))

    def _recovered(self, event: dict) -> None:
        self.stats.recoveries.append(self.recovery.event(event))
