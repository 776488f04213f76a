"""The world process: runs :class:`world.episodes.Lockstep` with its agents on the bus.

One tick: publish each agent's observation on ``agent/<id>/obs`` (and the world's state on
``world/state``, never waiting for anyone), collect every agent's ``act`` for that tick, step.
Any :class:`world.base.World` is served; ``world/scene`` answers with its static description.
The callback that receives a tick's last answer steps the world and publishes the next tick
itself, so a tick costs no thread hand-off inside this process.
``world/state`` is encoded only while something subscribes to it; ``world/states`` carries
the same states in batches of 50 ms, for viewers (one message per batch, not per tick).
Observations that get no answer within ``resend_after`` seconds are sent again; agents
answer a repeated tick with the same action, so loss or a slow start never changes a run.
Messages that fail validation, answer another tick, or come from unknown agents are dropped,
logged and counted.  ``world/history`` answers observers that attach mid-run with the
episode summaries so far (:mod:`world.history`, bounded) and, while something subscribes to
it, carries each new episode to observers with congestion control DROP.  The session is
given (I/O injected); this module never opens one.

Recovery: every ``checkpoint_every`` episodes the world records a checkpoint (episodes done,
next tick) through ``on_checkpoint``, once every agent has reported in an act's ``saved``
that it wrote its own (an act without ``saved``, from an agent that writes before it
acknowledges, counts at the acknowledgement).  Agents and world write on threads of their
own (:class:`bus.background.Background`), never inside a tick.  When a lost agent comes
back (liveliness), or when the world starts with ``resume``, it rolls the run back to its
newest checkpoint: it pauses the ticks, asks every agent to roll back (a query on
``agent/<id>/control``; an older checkpoint if one lacks it), truncates the episode log
through ``on_rollback`` (and its history) and carries on from the checkpoint's tick.  A
replayed tick carries the same bytes as the first time.

Evaluation (``evaluation``, a :class:`world.evaluation.EvaluationPlan`, announced in
``world/info``): after the last training episode the agents stay; the world asks each to
evaluate (an ``evaluate`` query on ``agent/<id>/control``, answered ``evaluating`` once its
final snapshot is on disk and published), lets ``prepare_evaluation`` make ready what the
passes need (the approximator's fits), then drives :class:`world.evaluation.EvaluationLoop`
tick by tick exactly as training (``eval_obs`` out, ``eval_act`` in, resends, drops), hands
the finished loop to ``on_evaluation`` and publishes its figures on ``world/evaluation``, on
which the agents leave.  An agent lost for ``agent_timeout`` during the evaluation ends it
with an error in that message; the training it followed is not affected.
"""

from __future__ import annotations

import logging
import threading
import time
from array import array
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import zenoh

from bus.background import Background
from bus.drops import DropCounter
from bus.keys import Keys
from bus.messages import (
    HISTORY_PAGE,
    STATE_BATCH,
    Act,
    EpisodeEnd,
    EvalAct,
    EvalObs,
    Evaluate,
    Evaluating,
    EvaluationResult,
    History,
    MessageError,
    Obs,
    ReplicatedAct,
    ReplicatedObs,
    Rollback,
    RolledBack,
    Scene,
    StateBatch,
    WorldInfo,
    WorldState,
)
from bus.session import payload_bytes
from world.base import World
from world.episodes import AgentView, EpisodeSummary, Lockstep, ReplicatedLockstep
from world.evaluation import EvaluationLoop, EvaluationPlan
from world.history import DEFAULT_LIMIT, EpisodeHistory

log = logging.getLogger("wolfpack.world")

STATE_BATCH_SECONDS = 0.05
"""world/states: a batch is published once its first state is this old (or it is full)."""
STATE_BATCH_BYTES = 1 << 20
"""... or once its states hold this many bytes (far below ``StateBatch.max_bytes``)."""


STALL_SECONDS = 0.005  # a tick slower than this is counted as a stall in the stats


class AgentLost(RuntimeError):
    """An expected agent did not join, or left the run and did not come back in time."""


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


class WorldServer:
    """Serve one run of ``episodes`` episodes of ``env`` to agents ``0..n-1``."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        env: World,
        info: WorldInfo,
        *,
        on_episode: Callable[[EpisodeSummary], None] | None = None,
        resend_after: float = 0.25,
        join_timeout: float = 120.0,
        agent_timeout: float = 30.0,
        checkpoint_every: int = 0,
        on_checkpoint: Callable[[int, int], None] | None = None,
        checkpoints: Callable[[], dict[int, int]] | None = None,
        on_rollback: Callable[[int], None] | None = None,
        on_recovery: Callable[[dict], None] | None = None,
        resume: bool = False,
        history_limit: int = DEFAULT_LIMIT,
        replicas: Sequence[World] = (),
        evaluation: EvaluationPlan | None = None,
        evaluation_envs: Sequence[World] = (),
        prepare_evaluation: Callable[[EvaluationPlan], None] | None = None,
        on_evaluation: Callable[[EvaluationLoop, float, str | None], dict] | None = None,
    ) -> None:
        """``replicas``: a replicated run's worlds (``env`` first); every tick steps each
        (``world.episodes.ReplicatedLockstep``, episodes drained every ``checkpoint_every``)
        and every agent gets one ``obs`` version 2 carrying all of them.

        ``evaluation``: the evaluation phase after training (see the module docstring), its
        lanes played in ``evaluation_envs`` (one world each); ``on_evaluation(loop,
        seconds, error)`` returns the report whose ``methods`` go out on
        ``world/evaluation``."""
        self.session = session
        self.keys = keys
        self.env = env
        self.replicas = list(replicas) if len(replicas) > 1 else [env]
        if self.replicas[0] is not env:
            raise ValueError("a replicated run's first world is env")
        self._replicated = len(self.replicas) > 1
        self.info = info
        self.agent_ids = list(info.agents)
        self.on_episode = on_episode
        self.resend_after = resend_after
        self.join_timeout = join_timeout
        self.agent_timeout = agent_timeout
        self.drops = DropCounter(log)
        self.stats = WorldStats()
        self._n_actions = info.action_space["n"]
        self._act_keys = {keys.act(i): i for i in self.agent_ids}
        self._info_bytes = info.encode()
        self._scene_bytes = Scene(
            run=info.run,
            world=env.kind,
            agents=tuple(info.agents),
            state_space=env.state_space.to_dict(),
            scene=env.scene(),
        ).encode()
        self._lock = threading.Lock()
        self._tick = -1
        self._loop: Lockstep | ReplicatedLockstep | None = None
        self._complete = False  # resumed from the checkpoint of the run's end
        self._tick_done = False
        self._pending: set[int] = set()
        self._actions: dict[int, int | None] = {}
        self._alive: set[int] = set()
        self._lost_since: dict[int, float] = {}
        self._alive_changed = threading.Event()
        self._finished = False
        self.checkpoint_every = checkpoint_every
        self.on_checkpoint = on_checkpoint
        self.checkpoints = checkpoints or dict
        self.on_rollback = on_rollback
        self.on_recovery = on_recovery
        self._resume = resume
        self._started = False
        self._paused = False
        self._rollback_wanted: str | None = None
        self._lost_at: float | None = None
        self._generation = 0
        # checkpoint boundaries (episodes done, next tick) waiting for every agent's `saved`
        self._unsaved: list[tuple[int, int]] = []
        self._saved = dict.fromkeys(self.agent_ids, 0)
        self._legacy_saved: set[int] = set()  # agents whose acts carry no `saved`
        self._writer = Background("world checkpoints", self._write_failed)
        self.history = EpisodeHistory(history_limit)
        self.history_queries = 0
        self._batch: list[bytes] = []  # encoded states not yet published on world/states
        self._batch_since = 0.0
        self._batch_bytes = 0
        self._states_watched = False
        self.evaluation = evaluation
        self.evaluation_envs = list(evaluation_envs)
        if evaluation is not None and len(self.evaluation_envs) != evaluation.lanes:
            raise ValueError(
                f"{evaluation.lanes} lanes need as many worlds, not {len(self.evaluation_envs)}"
            )
        self.prepare_evaluation = prepare_evaluation
        self.on_evaluation = on_evaluation
        self._evaluating = False
        self._eval_loop: EvaluationLoop | None = None
        self._eval_nil: tuple[bool, ...] = ()
        self._eval_counts: dict[int, tuple[int, dict]] = {}
        self._eval_first_tick = 0
        self._eval_abort: str | None = None

    # -- callbacks (zenoh threads) -----------------------------------------------------------
    def _on_act(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        aid = self._act_keys.get(key)
        if aid is None:
            self.drops.drop("act", "unknown-agent", key)
            return
        if self._evaluating:
            self._on_eval_act(aid, payload_bytes(sample))
            return
        try:
            if self._replicated:
                msg = ReplicatedAct.decode_for(
                    payload_bytes(sample), self._n_actions, len(self.replicas)
                )
            else:
                msg = Act.decode_for(payload_bytes(sample), self._n_actions)
        except MessageError as exc:
            self.drops.drop("act", exc.reason, f"agent {aid}: {exc}")
            return
        with self._lock:
            if self._paused:
                self.drops.drop("act", "rollback", f"agent {aid} tick {msg.tick}: rolling back")
            elif msg.tick != self._tick:
                why = "stale-tick" if msg.tick < self._tick else "future-tick"
                self.drops.drop("act", why, f"agent {aid} tick {msg.tick}, world at {self._tick}")
            elif aid not in self._pending:
                self.stats.duplicates += 1
            elif self._nil_pattern(msg.action) != self._tick_done:
                want = (
                    f"nil exactly at replicas {[r for r, d in enumerate(self._tick_done) if d]}"
                    if self._replicated
                    else "an acknowledgement (nil)"
                    if self._tick_done
                    else "an action"
                )
                self.drops.drop("act", "protocol", f"agent {aid} tick {msg.tick}: expected {want}")
            else:
                self._actions[aid] = msg.action
                self._pending.discard(aid)
                saved = msg.saved
                if saved is None:
                    self._legacy_saved.add(aid)
                elif saved > self._saved[aid]:
                    self._saved[aid] = saved
                    self._record_checkpoints()
                if not self._pending:
                    self._complete_tick()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = Keys.alive_parts(str(sample.key_expr))
        if parts is None or parts[0] != "agent" or not parts[1].isdigit():
            return
        aid = int(parts[1])
        if aid not in self.agent_ids:
            log.warning("an unexpected agent %d announced itself; it is ignored", aid)
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(aid)
                lost = self._lost_since.pop(aid, None)
                log.info("agent %d is alive", aid)
                if lost is not None and self._started and not self._finished:
                    self._rollback_wanted = f"agent {aid} rejoined"
                elif lost is not None and self._finished and self.evaluation is not None:
                    # a new process knows nothing of the evaluation
                    self._eval_abort = f"agent {aid} left and rejoined during the evaluation"
            else:
                self._alive.discard(aid)
                self._lost_since[aid] = time.monotonic()
                if self._lost_at is None:
                    self._lost_at = self._lost_since[aid]
                if self._finished:
                    log.info("agent %d left after the end of the run", aid)
                else:
                    log.warning("agent %d left", aid)
        self._alive_changed.set()

    def _on_state_matching(self, status: zenoh.MatchingStatus) -> None:
        self._state_watched = status.matching
        log.info("world/state %s", "has subscribers" if status.matching else "has no subscribers")

    def _on_info(self, query: zenoh.Query) -> None:
        query.reply(self.keys.world_info, self._info_bytes)

    def _on_scene(self, query: zenoh.Query) -> None:
        query.reply(self.keys.world_scene, self._scene_bytes)

    def _on_history(self, query: zenoh.Query) -> None:
        """``world/history?since=N``: up to HISTORY_PAGE episode summaries from N on.  Runs
        on the queryable's thread and holds only the history's own lock, briefly; the reply
        is sent with congestion control DROP, so a stalled observer cannot hold it up."""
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
        payload = self._history_payload(*self.history.page(since, HISTORY_PAGE))
        query.reply(
            self.keys.world_history, payload, congestion_control=zenoh.CongestionControl.DROP
        )

    def _history_payload(self, first: int, records: list, oldest: int, finished: int) -> bytes:
        return History.pack(
            agents=list(self.agent_ids),
            episodes=self.info.episodes,
            finished=finished,
            tick=max(self._tick, 0),
            retained_from=oldest,
            first=first,
            records=records,
        )

    def _on_history_matching(self, status: zenoh.MatchingStatus) -> None:
        self._history_watched = status.matching

    def _on_states_matching(self, status: zenoh.MatchingStatus) -> None:
        self._states_watched = status.matching

    # -- main loop ---------------------------------------------------------------------------
    def run(self) -> WorldStats:
        s, k = self.session, self.keys
        block = zenoh.CongestionControl.BLOCK
        obs_pubs = {
            i: s.declare_publisher(k.obs(i), congestion_control=block, express=True)
            for i in self.agent_ids
        }
        state_pub = s.declare_publisher(
            k.world_state, congestion_control=zenoh.CongestionControl.DROP
        )
        # Encode world/state only while someone subscribes (a viewer may attach at any time).
        self._state_watched = state_pub.matching_status.matching
        state_pub.declare_matching_listener(self._on_state_matching)
        episode_pub = s.declare_publisher(k.world_episode, congestion_control=block)
        # Observers also get each episode on world/history (DROP, and only while subscribed):
        # world/episode is BLOCK, for the agents, and a stalled observer must not hold it up.
        self._history_pub = s.declare_publisher(
            k.world_history, congestion_control=zenoh.CongestionControl.DROP
        )
        self._history_watched = self._history_pub.matching_status.matching
        self._history_pub.declare_matching_listener(self._on_history_matching)
        # ... and the states batched: one message per 50 ms costs far less than one per tick
        self._states_pub = s.declare_publisher(
            k.world_states, congestion_control=zenoh.CongestionControl.DROP
        )
        self._states_watched = self._states_pub.matching_status.matching
        self._states_pub.declare_matching_listener(self._on_states_matching)
        s.declare_subscriber(k.all_acts, self._on_act)
        s.declare_queryable(k.world_info, self._on_info)
        s.declare_queryable(k.world_scene, self._on_scene)
        s.declare_queryable(k.world_history, self._on_history)
        s.liveliness().declare_subscriber(k.alive_role("agent"), self._on_alive, history=True)
        token = s.liveliness().declare_token(k.alive("world", 0))
        self._eval_pub = s.declare_publisher(k.world_evaluation, congestion_control=block)
        try:
            self._wait_for_agents()
            self._serve(obs_pubs, state_pub, episode_pub)
            self._writer.close()
            if self.evaluation is not None:
                self._evaluate(obs_pubs)
            self._wait_for_agents_to_leave()
        finally:
            token.undeclare()
            self.stats.drops = self.drops.as_dict()
        return self.stats

    def _wait_for_agents(self, timeout: float | None = None) -> None:
        timeout = self.join_timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        log.info("waiting for agents %s on %s", self.agent_ids, self.keys.root)
        while True:
            with self._lock:
                missing = sorted(set(self.agent_ids) - self._alive)
            if not missing:
                log.info("all %d agents are alive; starting", len(self.agent_ids))
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise AgentLost(f"agents {missing} did not join {self.keys.root} within {timeout}s")
            self._alive_changed.wait(min(left, 1.0))
            self._alive_changed.clear()

    def _serve(self, obs_pubs, state_pub, episode_pub) -> None:
        """Publish tick 0, then let the act callback that completes a tick step the world
        and publish the next one (no hand-off to this thread on the hot path).  This thread
        only resends what got no answer, watches the agents and waits for the end."""
        self._pubs = (obs_pubs, state_pub, episode_pub)
        self._fatal: BaseException | None = None
        self._done = threading.Event()
        t_run = time.perf_counter()
        self._started = True
        if self._resume:
            self._rollback_wanted = "resume"
        else:
            self._loop = self._make_loop(0, 0)
            with self._lock:
                self._publish_tick()
        seen = -1
        stall: tuple[float, int, list[int]] | None = None  # (first resend, tick, agents)
        while not self._done.wait(0 if self._rollback_wanted else self.resend_after):
            self._check_agents()
            if self._rollback_wanted is not None:
                self._roll_back()
                stall = None
                continue
            with self._lock:
                if self._batch and time.perf_counter() - self._batch_since >= STATE_BATCH_SECONDS:
                    self._flush_states()  # ticks are slow: do not hold states back
                if self._tick != seen:  # progress since the last look
                    seen = self._tick
                    if stall is not None and time.monotonic() - stall[0] > 1.0:
                        self._recovered({"cause": f"no answer from agents {stall[2]}",
                                         "tick": stall[1], "lost_at": stall[0],
                                         "resumed_at": time.monotonic()})  # fmt: skip
                    stall = None
                    continue
                late = sorted(self._pending)
                if stall is None and late:
                    stall = (time.monotonic() - self.resend_after, self._tick, late)
                self.stats.resends += len(late)
                if self.stats.resends <= 3 or self.stats.resends % 100 == 0:
                    log.info("tick %d: no answer yet from %s; sending again", self._tick, late)
                for i in late:
                    obs_pubs[i].put(self._payloads[i])
        if self._fatal is not None:
            raise self._fatal
        self.stats.seconds = time.perf_counter() - t_run
        self._finished = True

    # -- recovery ----------------------------------------------------------------------------
    def _roll_back(self) -> None:
        """Pause, bring every agent back to the newest checkpoint all of them hold, go on
        from its tick (main thread)."""
        with self._lock:
            cause, self._rollback_wanted = self._rollback_wanted, None
            self._paused = True
            self._pending = set()
            loop = self._loop
            from_episode = self.info.episodes if self._complete else loop.episode if loop else None
        t0 = time.monotonic()
        lost_at, self._lost_at = self._lost_at, None
        log.warning("rolling back (%s)", cause)
        self._wait_for_agents(self.agent_timeout)
        self._writer.flush()  # the checkpoints recorded so far are on disk
        if self._writer.error is not None:
            raise self._writer.error
        cps = self.checkpoints()
        candidates = sorted({**cps, 0: cps.get(0, 0)}.items(), reverse=True)  # newest first
        for episode, tick in candidates:
            self._generation += 1
            missing = self._ask_rollback(Rollback(self._generation, episode, tick))
            if self._rollback_wanted is not None:  # someone left and came back meanwhile
                with self._lock:
                    self._paused = False
                return
            if not missing:
                break
            log.warning("agents %s lack the checkpoint of episode %d; trying an older one",
                        missing, episode)  # fmt: skip
        else:
            raise AgentLost("no checkpoint that every agent holds, not even the start")
        with self._lock:
            if self.on_rollback is not None:
                self.on_rollback(episode)
            self.history.truncate(episode)
            # the checkpoint of the run's end: training is over
            complete = self._complete = episode == self.info.episodes
            self._loop = None if complete else self._make_loop(episode, tick)
            self._unsaved = []
            self._saved = dict.fromkeys(self.agent_ids, episode)  # every agent holds it
            self.stats.episodes = episode
            now = time.monotonic()
            self._recovered(
                {
                    "cause": cause,
                    "from_episode": from_episode,
                    "to_episode": episode,
                    "tick": tick,
                    "lost_at": lost_at,
                    "resumed_at": now,
                    "handshake_s": round(now - t0, 3),
                }
            )
            log.warning("rolled back to episode %d, tick %d (%s)", episode, tick, cause)
            self._paused = False
            if complete:  # training is over: on to what follows it (the evaluation, if any)
                self._tick = tick - 1
                self._done.set()
            else:
                self._publish_tick()

    def _recovered(self, event: dict) -> None:
        """Record a recovery (times are time.monotonic(), comparable across processes of
        one machine; ``wall`` is the time of day)."""
        event["wall"] = round(time.time(), 3)
        self.stats.recoveries.append(event)
        if self.on_recovery is not None:
            self.on_recovery(event)

    def _ask_rollback(self, msg: Rollback) -> list[int]:
        """Query every agent's control until each answered; the ids that refused."""
        payload = msg.encode()
        todo, refused = set(self.agent_ids), []
        deadline = time.monotonic() + self.agent_timeout
        while todo:
            if time.monotonic() > deadline:
                raise AgentLost(f"agents {sorted(todo)} did not answer the rollback in time")
            if self._rollback_wanted is not None:
                return []
            for i in sorted(todo):
                for reply in self.session.get(self.keys.control(i), payload=payload,
                                              timeout=1.0):  # fmt: skip
                    if reply.ok is None:
                        log.warning("agent %d: %s", i, payload_bytes(reply.err).decode("utf-8",
                                    "replace"))  # fmt: skip
                        refused.append(i)
                        todo.discard(i)
                        continue
                    try:
                        ack = RolledBack.decode(payload_bytes(reply.ok))
                    except MessageError as exc:
                        self.drops.drop("rolled-back", exc.reason, exc)
                        continue
                    if (ack.agent, ack.generation) == (i, msg.generation):
                        todo.discard(i)
            if todo:
                time.sleep(0.1)
        return refused

    def _make_loop(self, episode: int, tick: int) -> Lockstep | ReplicatedLockstep:
        if self._replicated:
            return ReplicatedLockstep(
                self.replicas, self.info.episodes, drain_every=self.checkpoint_every,
                start_episode=episode, start_tick=tick,
            )  # fmt: skip
        return Lockstep(self.env, self.info.episodes, start_episode=episode, start_tick=tick)

    def _nil_pattern(self, action):
        """Where an act answers nil: a bool (one world) or one per replica."""
        if self._replicated:
            return tuple(a is None for a in action)
        return action is None

    def _publish_tick(self) -> None:
        """Send the current tick's observations (caller holds the lock)."""
        if self._replicated:
            self._publish_replicated_tick()
            return
        views = self._loop.views()
        v0 = views[0]
        self._tick = v0.tick
        self._tick_done = v0.done
        self._pending = set(self.agent_ids)
        self._actions = {}
        # agents that observe the same (the grid's joint observation, equal rewards) get the
        # same bytes: encode each distinct observation once
        payloads, by_view = {}, {}
        pack = Obs.pack
        for i, v in zip(self.agent_ids, views, strict=True):
            key = (v.observation, v.reward)
            p = by_view.get(key)
            if p is None:
                p = by_view[key] = pack(*v)
            payloads[i] = p
        self._payloads = payloads
        obs_pubs, state_pub, _ = self._pubs
        self._t_tick = time.perf_counter()
        for i in self.agent_ids:
            obs_pubs[i].put(self._payloads[i])
        self._publish_state(state_pub, views)

    def _publish_state(self, state_pub, views) -> None:
        """The tick's state on world/state and into the world/states batch, for whichever
        has a subscriber (caller holds the lock)."""
        if self._state_watched or self._states_watched:
            state = self._encode_state(views)
            if self._state_watched:
                state_pub.put(state)
            if self._states_watched:
                self._batch.append(state)
                self._batch_bytes += len(state)
                if len(self._batch) == 1:
                    self._batch_since = self._t_tick
                if (
                    len(self._batch) >= STATE_BATCH
                    or self._batch_bytes >= STATE_BATCH_BYTES
                    or self._t_tick - self._batch_since >= STATE_BATCH_SECONDS
                ):
                    self._flush_states()

    def _flush_states(self) -> None:
        """Publish the batched states on world/states (caller holds the lock)."""
        if self._batch:
            batch, self._batch, self._batch_bytes = self._batch, [], 0
            self._states_pub.put(StateBatch.pack(batch))

    def _publish_replicated_tick(self) -> None:
        loop = self._loop
        views = loop.views()
        self._tick = loop.tick
        # nil is due where an episode ends and where a replica is idle
        self._tick_done = tuple(
            e is None or d for e, d in zip(views[0].episode, loop.ending(), strict=True)
        )
        self._pending = set(self.agent_ids)
        self._actions = {}
        self._payloads = {
            i: ReplicatedObs(*v).encode() for i, v in zip(self.agent_ids, views, strict=True)
        }
        obs_pubs, state_pub, _ = self._pubs
        self._t_tick = time.perf_counter()
        for i in self.agent_ids:
            obs_pubs[i].put(self._payloads[i])
        if views[0].episode[0] is not None:
            v = views[0]
            self._publish_state(state_pub, [AgentView(
                v.tick, v.episode[0], v.step[0], v.observation[0], v.reward[0],
                v.terminated[0], v.truncated[0],
            )])  # fmt: skip

    def _complete_tick(self) -> None:
        """Every answer is in: step, report a finished episode, publish the next tick (caller
        holds the lock; runs on the act callback's thread)."""
        try:
            stats = self.stats
            dt = time.perf_counter() - self._t_tick
            stats.tick_seconds.append(dt)
            stats.ticks += 1
            if dt > STALL_SECONDS:
                stats.stalls += 1
                stats.stall_seconds += dt
            loop = self._loop
            ended = loop.advance([self._actions[i] for i in self.agent_ids])
            if ended is None:
                ended = ()
            elif not self._replicated:
                ended = (ended,)
            for summary in ended:
                stats.episodes += 1
                every = self.checkpoint_every
                done = stats.episodes
                # the run's end is a checkpoint too (resume then goes straight to what follows)
                boundary = every and (done % every == 0 or (loop.finished and summary is ended[-1]))
                if boundary and self.on_checkpoint:
                    self._unsaved.append((done, loop.tick))
                    for aid in self._legacy_saved:  # it wrote before it acknowledged
                        self._saved[aid] = max(self._saved[aid], done)
                    self._record_checkpoints()
                episode = EpisodeEnd(
                    summary.episode,
                    summary.steps,
                    summary.returns,
                    summary.delivered,
                    self._tick,
                    loop.finished and summary is ended[-1],
                    summary.replica,
                ).encode()
                self._pubs[2].put(episode)
                # the history numbers episodes as they finish (replicas finish out of order)
                self.history.append(done - 1, episode)
                if self._history_watched:
                    page = self._history_payload(
                        done - 1, [episode], self.history.retained_from, done
                    )
                    self._history_pub.put(page)
                if self.on_episode is not None:
                    self.on_episode(summary)
            if loop.finished:
                self._pending = set()
                self._flush_states()
                self._done.set()
            else:
                self._publish_tick()
        except Exception as exc:  # a bug or a full disk: end the run loudly, not silently
            log.exception("the world failed while stepping tick %d", self._tick)
            self._fatal = exc
            self._done.set()

    def _record_checkpoints(self) -> None:
        """Record (on the writer thread) every boundary that every agent has on disk (caller
        holds the lock)."""
        if not self._unsaved:
            return
        held = min(self._saved.values())
        while self._unsaved and self._unsaved[0][0] <= held:
            episode, tick = self._unsaved.pop(0)
            self._writer.submit(self.on_checkpoint, episode, tick)

    def _write_failed(self, exc: BaseException) -> None:
        log.error("the world could not record a checkpoint: %s", exc)
        self._fatal = exc
        self._done.set()

    def _encode_state(self, views) -> bytes:
        v = views[0]
        return WorldState(
            v.tick,
            v.episode,
            v.step,
            self.env.kind,
            self._loop.observation,
            self._loop.rewards,
            v.terminated,
            v.truncated,
            self.env.frame(),
        ).encode()

    def _check_eval_agents(self) -> None:
        """During the evaluation phase an agent that left ends it at once: a new process
        cannot take over its lanes in the middle of a pass (the figures would not be the
        run's), so the evaluation reports the loss instead of waiting for it."""
        with self._lock:
            gone = sorted(i for i in self._lost_since if i not in self._alive)
        if self._eval_abort is not None:
            raise AgentLost(self._eval_abort)
        if gone:
            raise AgentLost(f"agents {gone} left during the evaluation")

    def _check_agents(self) -> None:
        now = time.monotonic()
        with self._lock:
            gone = {i: now - t for i, t in self._lost_since.items() if i not in self._alive}
        for i, for_s in gone.items():
            if for_s > self.agent_timeout:
                raise AgentLost(f"agent {i} left the run and has not come back for {for_s:.0f}s")

    # -- the evaluation phase ----------------------------------------------------------------
    def _evaluate(self, obs_pubs) -> None:
        """Play the evaluation after training (main thread); publish its figures."""
        plan = self.evaluation
        assert plan is not None
        t0 = time.perf_counter()
        loop = EvaluationLoop(
            self.evaluation_envs,
            plan.starts,
            plan.methods,
            frames=self.env.kind != "grid",
            start_tick=self._tick + 1,
        )
        error = None
        self._done = threading.Event()
        try:
            self._generation += 1
            self._ask_evaluate(
                Evaluate(
                    self._generation,
                    loop.tick,
                    plan.starts_name,
                    len(plan.starts),
                    plan.lanes,
                    plan.methods,
                    plan.ask,
                    plan.escape,
                    plan.timeout,
                )
            )
            if self.prepare_evaluation is not None:
                self.prepare_evaluation(plan)
            self._check_eval_agents()  # one may have left while the models were fitted
            log.info(
                "evaluation: %d %s starts x %s in %d lanes",
                len(plan.starts),
                plan.starts_name,
                list(plan.methods),
                plan.lanes,
            )
            with self._lock:
                self._eval_loop = loop
                self._evaluating = True
                loop.begin_pass()
                self._publish_eval_tick()
            seen = -1
            while not self._done.wait(self.resend_after):
                self._check_eval_agents()
                with self._lock:
                    if self._tick != seen:
                        seen = self._tick
                        continue
                    late = sorted(self._pending)
                    self.stats.resends += len(late)
                    for i in late:
                        obs_pubs[i].put(self._payloads[i])
            if self._fatal is not None:
                raise self._fatal
            if self._eval_abort is not None:
                raise AgentLost(self._eval_abort)
        except AgentLost as exc:
            error = str(exc)
            log.error("the evaluation stopped: %s", exc)
        finally:
            with self._lock:
                self._evaluating = False
                self._pending = set()
        seconds = time.perf_counter() - t0
        report = {"methods": []}
        failed: BaseException | None = None
        if self.on_evaluation is not None:
            try:
                report = self.on_evaluation(loop, seconds, error)
            except Exception as exc:  # a full disk: the agents must still be let go
                log.exception("the world could not record the evaluation")
                failed, error = exc, error or f"the world could not record it: {exc}"
                report = {"methods": []}
        ticks = loop.tick - self._eval_first_tick if self._eval_loop is not None else 0
        self.stats.evaluation = {
            "ticks": ticks,
            "seconds": round(seconds, 3),
            "error": error,
            "methods": [m for m in plan.methods if m in loop.results],
        }
        self._eval_pub.put(
            EvaluationResult(
                self.info.run,
                plan.starts_name,
                len(plan.starts),
                tuple(report["methods"]),
                ticks,
                round(seconds, 3),
                error,
            ).encode()
        )
        if failed is not None:
            raise failed
        log.info(
            "evaluation done in %.1f s, %d ticks%s",
            seconds,
            ticks,
            f" (error: {error})" if error else "",
        )

    def _ask_evaluate(self, msg: Evaluate) -> None:
        """Query every agent's control with ``msg`` until each is ready (``evaluating``)."""
        payload = msg.encode()
        todo = set(self.agent_ids)
        deadline = time.monotonic() + self.agent_timeout
        self._eval_first_tick = msg.tick
        while todo:
            self._check_eval_agents()
            if time.monotonic() > deadline:
                raise AgentLost(f"agents {sorted(todo)} did not take up the evaluation in time")
            for i in sorted(todo):
                for reply in self.session.get(self.keys.control(i), payload=payload, timeout=5.0):
                    if reply.ok is None:
                        why = payload_bytes(reply.err).decode("utf-8", "replace")
                        raise AgentLost(f"agent {i} refused the evaluation: {why}")
                    try:
                        ack = Evaluating.decode(payload_bytes(reply.ok))
                    except MessageError as exc:
                        self.drops.drop("evaluating", exc.reason, exc)
                        continue
                    if (ack.agent, ack.generation) == (i, msg.generation):
                        log.info(
                            "agent %d evaluates a learner of %d episodes, %d states",
                            i,
                            ack.episodes,
                            ack.states,
                        )
                        todo.discard(i)
            if todo:
                time.sleep(0.1)

    def _on_eval_act(self, aid: int, payload: bytes) -> None:
        loop = self._eval_loop
        try:
            msg = EvalAct.decode_for(payload, self._n_actions, loop.lanes)
        except MessageError as exc:
            self.drops.drop("eval-act", exc.reason, f"agent {aid}: {exc}")
            return
        with self._lock:
            if not self._evaluating:
                self.drops.drop("eval-act", "stale-tick", f"agent {aid}: the evaluation is over")
            elif msg.tick != self._tick:
                why = "stale-tick" if msg.tick < self._tick else "future-tick"
                self.drops.drop("eval-act", why, f"agent {aid} tick {msg.tick}, at {self._tick}")
            elif aid not in self._pending:
                self.stats.duplicates += 1
            elif tuple(a is None for a in msg.action) != self._eval_nil:
                self.drops.drop(
                    "eval-act", "protocol", f"agent {aid} tick {msg.tick}: nil in the wrong lanes"
                )
            elif msg.answered + sum(msg.fallbacks.values()) > loop.lanes:
                self.drops.drop("eval-act", "range", f"agent {aid}: more answers than lanes")
            else:
                self._actions[aid] = msg.action
                self._eval_counts[aid] = (msg.answered, msg.fallbacks)
                self._pending.discard(aid)
                if not self._pending:
                    self._complete_eval_tick()

    def _publish_eval_tick(self) -> None:
        """Send the current evaluation tick's observations (caller holds the lock)."""
        loop = self._eval_loop
        views = loop.views()
        self._tick = loop.tick
        self._eval_nil = loop.expected_nil()
        self._pending = set(self.agent_ids)
        self._actions = {}
        self._eval_counts = {}
        self._payloads = {
            i: EvalObs(*v).encode() for i, v in zip(self.agent_ids, views, strict=True)
        }
        obs_pubs = self._pubs[0]
        for i in self.agent_ids:
            obs_pubs[i].put(self._payloads[i])

    def _complete_eval_tick(self) -> None:
        """Every answer of an evaluation tick is in: step the lanes, publish the next tick
        (caller holds the lock; runs on the act callback's thread)."""
        try:
            loop = self._eval_loop
            failures: Counter = Counter()
            answered = 0
            for n, f in self._eval_counts.values():
                answered += n
                failures.update(f)
            loop.advance([self._actions[i] for i in self.agent_ids], answered, failures)
            if not loop.in_pass and not loop.finished:
                log.info("evaluation: a pass is done at tick %d; next %s", loop.tick, loop.method)
                loop.begin_pass()
            if loop.finished:
                self._pending = set()
                self._done.set()
            else:
                self._publish_eval_tick()
        except Exception as exc:
            log.exception("the world failed while stepping evaluation tick %d", self._tick)
            self._fatal = exc
            self._done.set()

    def _wait_for_agents_to_leave(self, timeout: float = 10.0) -> None:
        """Agents leave once they saw the final episode summary; give them the time to."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if not self._alive:
                    return
            self._alive_changed.wait(0.2)
            self._alive_changed.clear()
        log.warning("agents %s still alive %.0fs after the end of the run", self._alive, timeout)
