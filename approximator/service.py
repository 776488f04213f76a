"""The approximator service: kernel and MLP models fitted on demand from the agents'
Q-table snapshots, answering actions for states the Q-tables never visited (section 3.4).

Given a session (I/O injected; this module never opens one) it:

* subscribes to ``agent/*/snapshot`` and keeps the newest snapshot of every agent (by
  episodes learned, then snapshot version), in memory and in the :class:`ModelStore`, so it
  can fit after the agents have left; before a fit it also queries ``agent/*/snapshot``
  for anything newer;
* learns the observation and action spaces from ``world/info`` (cached too);
* ``approximator/fit`` (queryable): fits the requested methods on the cached snapshots.
  Fits are serialised (one at a time, on the fit queryable's own thread); act queries go on
  being answered by the previous model until the new one is ready, then it is swapped in
  and saved;
* ``approximator/act`` (queryable): one action per agent per state (only the asking agent's
  when the query names it), the model version, and the distance to the nearest training
  state; each answer is also published on ``approximator/answers`` (congestion control
  DROP, for viewers; encoded only while something subscribes).  Replied from zenoh's own
  thread (no hand-off to a Python thread); a state is computed once per model version
  (:class:`approximator.cache.AnswerCache`), however many agents ask for it;
* declares ``alive/approximator/0``.

A bad request gets an ``error`` reply (reason and message), is logged and counted like
every other drop, and the service carries on.
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from collections.abc import Callable
from operator import itemgetter

import numpy as np
import zenoh
from zenoh.handlers import Callback

from approximator.base import ModelError
from approximator.cache import DEFAULT_STATES, AnswerCache
from approximator.data import from_snapshots
from approximator.models import build_model
from approximator.store import ModelStore
from bus.approximation import ActRequest, ActResult, Answer, ErrorReply, FitRequest, FitResult
from bus.codec import MessageError
from bus.drops import DropCounter
from bus.errors import ReasonError
from bus.keys import Keys
from bus.run import SnapshotMsg, WorldInfo
from bus.session import payload_bytes
from learner.snapshot import SnapshotError, unpack_snapshot
from world.spaces import MultiDiscrete

log = logging.getLogger("wolfpack.approximator")
_first, _second = itemgetter(0), itemgetter(1)


class RequestError(ReasonError):
    """A request the service refuses; ``reason`` goes into its error reply."""


def act_result_bytes(
    method: str,
    version: int,
    agents: tuple[int, ...],
    rows: tuple[tuple[int, ...], ...],
    distance: tuple[float, ...],
    agent: int | None = None,
) -> bytes:
    """The act reply's bytes (:meth:`bus.approximation.ActResult.pack`): every agent's
    actions, or ``agent``'s column alone (RequestError if it is not one of ``agents``;
    MessageError if the reply would be oversized)."""
    if agent is not None:
        try:
            col = agents.index(agent)
        except ValueError:
            raise RequestError(
                "unknown-agent", f"agent {agent} is not one of the run's agents {list(agents)}"
            ) from None
        agents = (agent,)
        rows = tuple([(r[col],) for r in rows])
    return ActResult.pack(method, version, agents, rows, distance)


class ApproximatorService:
    """Serve the approximator of run ``keys`` until ``stop`` is set."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        store: ModelStore,
        *,
        query_timeout: float = 2.0,
        on_fit: Callable[[dict], None] | None = None,
        cache_states: int = DEFAULT_STATES,
    ) -> None:
        self.session = session
        self.keys = keys
        self.store = store
        self.query_timeout = query_timeout
        self.on_fit = on_fit
        self.drops = DropCounter(log)
        self.counts = {"fits": 0, "act_queries": 0, "states_answered": 0, "snapshots": 0}
        self.cache = AnswerCache(cache_states)
        self._bounds: tuple[object, int, np.ndarray, np.ndarray] | None = None  # (space of)
        self._lock = threading.Lock()  # guards snapshots, info, models
        self._fit_lock = threading.Lock()  # one fit at a time
        self._snapshots: dict[int, SnapshotMsg] = store.load_snapshots()
        self._info: WorldInfo | None = store.load_info()
        self._models: dict[str, tuple[object, dict]] = store.load_models()
        for model, _ in self._models.values():  # warm up before the first query
            model.act(model.train_observations[:1])
        self._answers = None
        self._act_key: zenoh.KeyExpr | None = None
        self._answers_watched = False
        if self._models:
            log.info(
                "reloaded models %s from %s",
                {m: r["version"] for m, (_, r) in self._models.items()},
                store.path,
            )

    # -- snapshots and info -----------------------------------------------------------------
    def _on_snapshot(self, sample: zenoh.Sample) -> None:
        self._take_snapshot(payload_bytes(sample))

    def _take_snapshot(self, payload: bytes) -> bool:
        try:
            msg = SnapshotMsg.decode(payload)
            unpack_snapshot(msg.data)
        except MessageError as exc:
            self.drops.drop("snapshot", exc.reason, exc)
            return False
        except SnapshotError as exc:
            self.drops.drop("snapshot", "malformed", exc)
            return False
        info = self._info
        if info is not None and msg.agent not in info.agents:
            self.drops.drop("snapshot", "unknown-agent", f"agent {msg.agent}")
            return False
        with self._lock:
            old = self._snapshots.get(msg.agent)
            if old is not None and (old.episode, old.snapshot_version) >= (
                msg.episode,
                msg.snapshot_version,
            ):
                return False
            self._snapshots[msg.agent] = msg
            self.counts["snapshots"] += 1
        self.store.save_snapshot(payload, msg.agent)
        return True

    def _fetch_info(self) -> None:
        """Ask ``world/info``; a world with a different spec than the cached one starts a
        new run under the same name, so the snapshots cached from the old one are dropped."""
        for reply in self.session.get(self.keys.world_info, timeout=self.query_timeout):
            if reply.ok is None:
                continue
            raw = payload_bytes(reply.ok)
            try:
                info = WorldInfo.decode(raw)
            except MessageError as exc:
                self.drops.drop("info", exc.reason, exc)
                continue
            with self._lock:
                old = self._info
                if old is not None and old.spec_digest != info.spec_digest:
                    log.warning("a new run %s (spec %s): dropping the cached snapshots",
                                self.keys.root, info.spec_digest)  # fmt: skip
                    self._snapshots.clear()
                    self.store.clear_snapshots()
                if old is not None and old.observation_space != info.observation_space:
                    self.cache.clear()  # its states were checked against the old space
                self._info = info
            self.store.save_info(raw)
            return

    def _on_world_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            threading.Thread(target=self._fetch_info, daemon=True).start()

    def _refresh(self) -> None:
        """Ask the world for its info (if not known) and the agents for newer snapshots;
        whoever has left simply does not answer."""
        if self._info is None:
            self._fetch_info()
        for reply in self.session.get(self.keys.all_snapshots, timeout=self.query_timeout):
            if reply.ok is not None:
                self._take_snapshot(payload_bytes(reply.ok))

    @property
    def space(self) -> MultiDiscrete | None:
        info = self._info
        return None if info is None else MultiDiscrete.from_dict(info.observation_space)

    # -- fit --------------------------------------------------------------------------------
    def _on_fit(self, query: zenoh.Query) -> None:
        try:
            req = FitRequest.decode(payload_bytes(query))
        except MessageError as exc:
            self._refuse(query, "fit", exc.reason, str(exc))
            return
        try:
            with self._fit_lock:
                result = self.fit(req.methods, req.options)
        except RequestError as exc:
            self._refuse(query, "fit", exc.reason, str(exc))
            return
        query.reply(self.keys.approximator_fit, result.encode())

    def fit(self, methods, options: dict | None = None) -> FitResult:
        """Fit ``methods`` on the newest snapshots; RequestError says why not."""
        options = options or {}
        models = {}
        for m in methods:  # all options are checked before anything is fitted
            try:
                models[m] = build_model(m, options.get(m, {}))
            except ModelError as exc:
                raise RequestError("options", f"{m}: {exc}") from None
        self._refresh()
        space, info = self.space, self._info
        if info is None:
            raise RequestError("no-world", f"no world/info from {self.keys.root} yet")
        with self._lock:
            snaps = {a: s for a, s in self._snapshots.items() if a in info.agents}
        if not snaps:
            raise RequestError("no-snapshots", f"no agent of {self.keys.root} sent a snapshot yet")
        try:
            data = from_snapshots({a: s.data for a, s in snaps.items()}, space)
        except (SnapshotError, ValueError) as exc:
            raise RequestError("snapshots", f"the snapshots cannot be used: {exc}") from None
        records = []
        for m, model in models.items():
            try:
                report = model.fit(data, space)
                model.act(data.observations[:1])  # warm up (torch's first call is slow)
            except (ModelError, ValueError) as exc:
                raise RequestError("fit", f"{m}: {exc}") from None
            with self._lock:
                old = self._models.get(m)
                version = (
                    old[1]["version"]
                    if old
                    else self.store.load_records().get(m, {}).get("version", 0)
                ) + 1
                record = {
                    "method": m,
                    "version": version,
                    "samples": report.samples,
                    "accuracy": round(report.accuracy, 6),
                    "seconds": round(report.seconds, 4),
                    "options": model.summary(),
                    "snapshots": {str(a): s.episode for a, s in snaps.items()},
                }
                self._models[m] = (model, record)  # the new model answers from now on
            self.store.save_model(m, model.to_bytes(), record)
            self.counts["fits"] += 1
            log.info(
                "fitted %s v%d on %d samples in %.2fs (training accuracy %.3f)",
                m, version, report.samples, report.seconds, report.accuracy,
            )  # fmt: skip
            records.append(record)
            if self.on_fit is not None:
                self.on_fit(record)
        # what the fit left (models, torch's modules after a first MLP fit) out of the cyclic
        # GC's reach: a full collection would otherwise walk it during act queries
        gc.collect()
        gc.freeze()
        return FitResult(tuple(records), {str(a): s.episode for a, s in snaps.items()})

    # -- act --------------------------------------------------------------------------------
    def _on_act(self, query: zenoh.Query) -> None:
        """On zenoh's receiving thread (``Callback(indirect=False)``): decode, answer, reply,
        and drop the query at once so the final reply goes out with the answer."""
        t0 = time.perf_counter()
        try:
            p = query.payload
            req = ActRequest.decode(b"" if p is None else p.to_bytes())
            version, agents, rows, distance = self.answer(req.states, req.method)
            reply = act_result_bytes(req.method, version, agents, rows, distance, req.agent)
        except (MessageError, RequestError) as exc:
            self._refuse(query, "act", exc.reason, str(exc))
            query.drop()
            return
        query.reply(self._act_key, reply)
        query.drop()
        counts = self.counts
        counts["act_queries"] += 1
        counts["states_answered"] += len(req.states)
        if self._answers is not None and self._answers_watched:
            latency = (time.perf_counter() - t0) * 1e6
            self._answers.put(Answer(req.method, version, req.states, rows, latency).encode())

    def act(self, states, method: str, agent: int | None = None) -> ActResult:
        """Actions for ``states`` (every agent's, or ``agent``'s alone); RequestError (or
        MessageError, for an oversized reply) says why not."""
        version, agents, rows, distance = self.answer(tuple(map(tuple, states)), method)
        return ActResult.decode(act_result_bytes(method, version, agents, rows, distance, agent))

    def _space_bounds(self, info: WorldInfo | None, model) -> tuple[int, np.ndarray, np.ndarray]:
        """(width, low, high) of the states a query may ask for, computed once per space."""
        space = info.observation_space if info is not None else model.space
        b = self._bounds
        if b is None or b[0] is not space:
            sp = MultiDiscrete.from_dict(space) if info is not None else space
            b = self._bounds = (space, len(sp.low), np.array(sp.low), np.array(sp.high))
        return b[1], b[2], b[3]

    def answer(
        self, states: tuple[tuple[int, ...], ...], method: str
    ) -> tuple[int, tuple[int, ...], tuple[tuple[int, ...], ...], tuple[float, ...]]:
        """(model version, agents, every agent's action per state, distance per state) for an
        act query.  States the cache holds for the model's version are not computed again;
        the others are checked against the space and computed in one batch (each distinct
        state once).  RequestError says why not."""
        with self._lock:
            entry = self._models.get(method)
            info = self._info
        if entry is None:
            raise RequestError("no-model", f"no {method} model yet: ask approximator/fit first")
        model, record = entry
        version = record["version"]
        width, lo, hi = self._space_bounds(info, model)
        if len(states[0]) != width:
            raise RequestError("width", f"states have {len(states[0])} elements, the space {width}")
        agents = info.agents if info is not None else tuple(range(model._n_agents))
        cache = self.cache
        got = cache.lookup(method, version, states)
        missing = (
            list(dict.fromkeys(s for s, e in zip(states, got, strict=True) if e is None))
            if None in got
            else ()
        )
        if missing:
            obs = np.array(missing, dtype=np.int64)
            bad = np.nonzero(np.any((obs < lo) | (obs > hi), axis=1))[0]
            if len(bad):
                raise RequestError(
                    "range",
                    f"state {obs[bad[0]].tolist()} lies outside {lo.tolist()}..{hi.tolist()}",
                )
            acts, dist = model.act(obs)
            new = dict(
                zip(missing, zip(map(tuple, acts.tolist()), map(float, dist), strict=True),
                    strict=True)
            )  # fmt: skip
            cache.store(method, version, missing, list(new.values()))
            got = [new[s] if e is None else e for s, e in zip(states, got, strict=True)]
        cache.count(len(states) - len(missing), len(missing))
        return version, agents, tuple(map(_first, got)), tuple(map(_second, got))

    def _on_answers_matching(self, status: zenoh.MatchingStatus) -> None:
        self._answers_watched = status.matching

    def _refuse(self, query: zenoh.Query, what: str, reason: str, message: str) -> None:
        self.drops.drop(what, reason, message)
        query.reply_err(ErrorReply(reason, message[:8000]).encode())

    # -- main -------------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> dict:
        s, k = self.session, self.keys
        self._answers = s.declare_publisher(
            k.approximator_answers, congestion_control=zenoh.CongestionControl.DROP
        )
        # encode answers only while someone subscribes (a viewer may attach at any time)
        self._answers_watched = self._answers.matching_status.matching
        self._answers.declare_matching_listener(self._on_answers_matching)
        s.declare_subscriber(k.all_snapshots, self._on_snapshot)
        s.declare_queryable(k.approximator_fit, self._on_fit)
        self._act_key = zenoh.KeyExpr(k.approximator_act)
        # replied on zenoh's thread: no hand-off to a Python thread and its queue
        s.declare_queryable(k.approximator_act, Callback(self._on_act, indirect=False))
        s.liveliness().declare_subscriber(k.alive_role("world"), self._on_world_alive, history=True)
        token = s.liveliness().declare_token(k.alive("approximator", 0))
        log.info("approximator of %s is up (%d cached snapshots)", k.root, len(self._snapshots))
        try:
            while not stop.wait(0.5):
                pass
        finally:
            token.undeclare()
        return self.stats()

    def stats(self) -> dict:
        with self._lock:
            models = {m: r["version"] for m, (_, r) in self._models.items()}
            snaps = {str(a): s.episode for a, s in self._snapshots.items()}
        return {
            **self.counts,
            "cache": {
                "hits": self.cache.hits,
                "misses": self.cache.misses,
                "max_states": self.cache.max_states,
            },
            "models": models,
            "snapshots_cached": snaps,
            "drops": self.drops.as_dict(),
        }
