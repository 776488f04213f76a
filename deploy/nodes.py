"""Entry points of the processes: router, world, agent.

Each opens its Zenoh session (``with``, so it is always closed), builds the pure core from
the spec exactly as the in-process trainer does, hands both to its shell
(:class:`world.server.WorldServer`, :class:`agents.process.AgentProcess`) and writes what it
leaves behind into the run directory.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import threading
import time
from pathlib import Path

import zenoh

from agents.process import AgentProcess
from agents.robot import Robot
from bus.keys import Keys
from bus.run import WorldInfo
from bus.session import connect_endpoints, open_session, query_one, wait_alive
from deploy.lifeline import watch_links
from deploy.local import make_robot
from deploy.rundirs import claim_run
from deploy.spec import RunSpec, SpecError, spec_from_dict
from deploy.supervisor import EVALUATION_FAILED
from deploy.world_stats import whole_run
from learner.base import Learner
from learner.registry import load_learner
from storage.rundir import RunDir
from world.history import DEFAULT_LIMIT as DEFAULT_HISTORY
from world.server import Evaluation, Timeouts, WorldServer
from world.server.roster import PhaseStopped
from world.spaces import MultiDiscrete

log = logging.getLogger("wolfpack")


class JoinError(RuntimeError):
    """An agent cannot take part in the run it was pointed at."""


def peak_rss_kib() -> int:
    """This process's peak resident set size (VmHWM), in KiB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def settle_heap() -> None:
    """Before the first tick: move everything built so far (modules, the spec, the world) out
    of the cyclic GC's reach, so that a full collection during the run walks only what the
    run itself allocates (on this machine a full collection of a fresh process's ~25,000
    objects takes 5-20 ms, a stall of every process waiting on this one)."""
    gc.collect()
    gc.freeze()


def run_router(
    conf: zenoh.Config,
    run: str | None = None,
    runs_dir: Path | None = None,
    stop: threading.Event | None = None,
) -> None:
    """A Zenoh router in this process, until ``stop`` is set or the process is signalled.
    With ``run`` it announces ``alive/router/0`` of that run, and with ``runs_dir`` too it
    leaves ``router-0.stats.json`` in the run directory when it stops."""
    stop = stop or threading.Event()
    t0 = time.monotonic()
    try:
        with open_session(conf) as session:
            token = None
            if run is not None:
                token = session.liveliness().declare_token(Keys(run).alive("router", 0))
            log.info("router %s is up", session.zid())
            try:
                while not stop.wait(1.0):
                    pass
            finally:
                if token is not None:
                    token.undeclare()
    finally:
        if run is not None and runs_dir is not None:
            stats = {"seconds": round(time.monotonic() - t0, 3), "peak_rss_kib": peak_rss_kib()}
            RunDir(runs_dir / run).write_stats("router", 0, stats)


class RunStore:
    """The world's run store (``world.server.RunStore``) in the run directory: the episode
    log, the checkpoint file, the recoveries; ``on_checkpoint`` is called after each
    checkpoint is recorded (off the tick)."""

    def __init__(self, run_dir: RunDir, episodes, on_checkpoint=None) -> None:
        self.run_dir, self.episodes = run_dir, episodes
        self.on_checkpoint = on_checkpoint

    def episode(self, summary) -> None:
        self.episodes.append(summary.to_dict())

    def checkpoint(self, episode: int, tick: int) -> None:
        self.run_dir.write_checkpoint(episode, tick)
        if self.on_checkpoint is not None:
            self.on_checkpoint()

    def checkpoints(self) -> dict[int, int]:
        return self.run_dir.read_checkpoints()

    def rollback(self, episode: int) -> None:
        self.episodes.truncate(episode)

    def recovery(self, event: dict) -> None:
        self.run_dir.append_recovery(event)


def world_info(spec: RunSpec, env, evaluation: dict | None = None) -> WorldInfo:
    return WorldInfo(
        run=spec.run.name,
        world=spec.world.kind,
        spec=spec.to_dict(),
        spec_digest=spec.digest(),
        agents=tuple(range(spec.world.agents)),
        observation_space=env.observation_space.to_dict(),
        action_space={"n": env.n_actions, "names": list(env.action_names)},
        episodes=spec.run.episodes,
        max_steps=spec.world.max_steps,
        replicas=spec.world.replicas,
        evaluation=evaluation,
    )


class EvaluationFailed(RuntimeError):
    """Training is over and the evaluation after it failed (``eval-<starts>.json`` says
    why): exit code 3, which ``up`` does not restart."""

    exit_code = EVALUATION_FAILED


class NoModels(PhaseStopped):
    """The approximator service could not be reached or could not fit the evaluation's
    models: the evaluation stops before its passes (rows equal to the tables' own would
    pass for results)."""


APPROXIMATOR_WAIT = 20.0
"""Seconds the world waits for the approximator service before the evaluation's fits."""
ALONE_FOR = 10.0
"""Seconds a world or agent goes on with no router and no peer before it gives up."""


def run_world(
    spec: RunSpec,
    conf: zenoh.Config,
    runs_dir: Path,
    *,
    timeouts: Timeouts = Timeouts(),  # noqa: B008 (frozen)
    resume: bool = False,
    overwrite: bool = False,
    history_limit: int = DEFAULT_HISTORY,
    evaluate: str | None = None,
    policy: str = "greedy",
    approximator_wait: float = APPROXIMATOR_WAIT,
) -> dict:
    """The world of ``spec``, writing its run directory under the directory's lock (its
    own, or the one ``up`` handed down).  ``resume``: continue the run in ``runs_dir`` from
    its newest consistent checkpoint (rolling back every agent to it), or from its start if
    it has none; ``overwrite``: clear a run of that name first (a new run's name must be
    free).  ``evaluate`` (a start set): after training, fit kernel and MLP on the
    approximator service (waiting ``approximator_wait`` seconds for it) and play the
    evaluation phase with the agent processes (``eval-<starts>.json``, what ``wolfpack
    eval`` writes; ``policy``: how the agents choose in it, ``agents.choice``, and
    ``eval-<starts>-<policy>.json`` unless greedy); EvaluationFailed if it could not be
    played."""
    run_dir = RunDir(runs_dir / spec.run.name)
    with claim_run(run_dir, resume=resume, overwrite=overwrite,
                   command=f"wolfpack world --run {spec.run.name}") as lock:  # fmt: skip
        create = not resume and not lock.inherited  # this world creates the run
        return _serve_world(spec, conf, run_dir, timeouts=timeouts, resume=resume,
                            history_limit=history_limit, evaluate=evaluate, policy=policy,
                            approximator_wait=approximator_wait, create=create)  # fmt: skip


def _serve_world(spec, conf, run_dir: RunDir, *, timeouts, resume, history_limit, evaluate,
                 policy, approximator_wait, create) -> dict:  # fmt: skip
    keys = Keys(spec.run.name)
    worlds = spec.world.build_replicas(spec.world_seed())
    env = worlds[0]
    keep = 0
    if resume:
        cps = run_dir.read_checkpoints()  # a damaged file fails here, naming itself
        keep = max(cps, default=0)
        log.info("resuming %s: checkpoints at episodes %s", spec.run.name, sorted(cps) or "none")
    stats_file = _WorldStatsFile(run_dir, resume)
    plan = None
    if evaluate is not None:
        from deploy.evaluation import evaluation_plan, evaluation_worlds

        plan = evaluation_plan(spec, env, evaluate, ("qtable", "kernel", "mlp"), policy=policy)
    with contextlib.ExitStack() as stack:
        session = stack.enter_context(open_session(conf))
        if create:  # the bus is reached: the run begins, its spec written once, here
            run_dir.write_spec(spec.to_toml())
        episodes = stack.enter_context(run_dir.episodes_writer(keep))
        links = watch_links(session, connect_endpoints(conf), alone_for=ALONE_FOR, what="the world")
        evaluation = None
        if plan is not None:
            hooks = _evaluation_hooks(spec, env, run_dir, session, keys, plan, approximator_wait)
            evaluation = Evaluation(plan, evaluation_worlds(spec, plan), **hooks)
        server = WorldServer(
            session,
            keys,
            worlds,
            world_info(spec, env, None if plan is None else plan.announcement()),
            store=RunStore(run_dir, episodes, on_checkpoint=lambda: stats_file.write(server)),
            timeouts=timeouts,
            checkpoint_every=spec.checkpoint_every,
            resume=resume,
            history_limit=history_limit,
            evaluation=evaluation,
            shaping=spec.shaping(),
        )
        try:
            settle_heap()
            stats = server.run()
        finally:
            links.set()
            stats_file.write(server, final=True)
    s = stats.to_dict()
    log.info(
        "run %s done: %d episodes, %d ticks, %.0f ticks/s, tick p50 %s us p99 %s us, "
        "%d resends, drops %s",
        spec.run.name, s["episodes"], s["ticks"], s["ticks_per_second"] or 0,
        s["tick_latency_us"]["p50"], s["tick_latency_us"]["p99"], s["resends"], s["drops"] or 0,
    )  # fmt: skip
    if plan is not None:
        failed = _evaluation_failed(run_dir, plan)
        if failed:
            raise EvaluationFailed(f"the evaluation failed: {failed}")
    return s


def _evaluation_failed(run_dir: RunDir, plan) -> str | None:
    from deploy.eval_report import evaluation_failure, evaluation_name
    from deploy.evaluation import plan_choice

    path = run_dir.path / f"{evaluation_name(plan.starts_name, plan_choice(plan).label)}.json"
    try:
        ev = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        return f"no evaluation was recorded ({path}: {exc})"
    return evaluation_failure(ev)


class _WorldStatsFile:
    """``world-0.stats.json``: this world's figures and the whole run's
    (:mod:`deploy.world_stats`), rewritten at checkpoints (at most every ``every`` seconds)
    and when the world stops."""

    def __init__(self, run_dir: RunDir, resume: bool, every: float = 5.0) -> None:
        self.run_dir, self.every = run_dir, every
        self.earlier = _earlier_world_stats(run_dir) if resume else None
        self._last = -float("inf")  # the first checkpoint writes at once
        self._lock = threading.Lock()  # checkpoints write from the world's writer thread
        self._closed = False

    def write(self, server: WorldServer, *, final: bool = False) -> None:
        with self._lock:
            now = time.monotonic()
            if self._closed or (not final and now - self._last < self.every):
                return
            self._last, self._closed = now, final
            self._write(server)

    def _write(self, server: WorldServer) -> None:
        mine = server.stats.to_dict()
        seconds = server.serving_seconds()
        mine.update(
            seconds=round(seconds, 3),
            ticks_per_second=round(mine["ticks"] / seconds, 1) if seconds else None,
            drops=server.drops.as_dict(),
            history_queries=server.history_queries,
            peak_rss_kib=peak_rss_kib(),
        )
        mine["whole_run"] = whole_run(mine, server.stats.tick_seconds[:], self.earlier)
        self.run_dir.write_stats("world", 0, mine)


def _earlier_world_stats(run_dir: RunDir) -> dict | None:
    """The whole run's figures so far, from the stats file of the world this one resumes."""
    p = run_dir.path / "world-0.stats.json"
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        return None
    except ValueError:
        log.warning("%s is not JSON: the report will count this world's figures only", p)
        return None
    return doc.get("whole_run") or doc  # a file of a build before whole_run: one process


def _evaluation_hooks(
    spec: RunSpec, env, run_dir: RunDir, session, keys: Keys, plan, approximator_wait: float
) -> dict:
    """The world's side of the evaluation: fit the plan's models on the approximator service
    (over the world's session) before the passes, write ``eval-<starts>.json`` after them.
    A service that is not there, or cannot fit, stops the evaluation (NoModels)."""
    from approximator.client import ApproximatorClient, ServiceError
    from deploy.eval_report import loop_results, write_evaluation
    from deploy.evaluation import plan_choice

    fits: list = []

    def prepare(_plan) -> None:
        methods = [m for m in plan.methods if m != "qtable"]
        try:
            # it may still be starting (a resumed run has no training to wait through)
            alive = keys.alive("approximator", 0)
            if not wait_alive(session, alive, timeout=approximator_wait):
                raise ServiceError(
                    "no-service", f"no approximator service on {keys.root} ({alive} "
                    f"announced by no one within {approximator_wait:g}s; start `wolfpack "
                    f"approximator --run {spec.run.name}`)",
                )  # fmt: skip
            fit = ApproximatorClient(session, keys).fit(methods, timeout=300)
        except ServiceError as exc:
            fits.append({"error": str(exc), "reason": exc.reason})
            raise NoModels(f"the approximator fitted no models ({exc})") from None
        for m in fit.models:
            log.info(
                "fitted %s v%d on %d samples in %.2f s (training accuracy %.3f)",
                m["method"],
                m["version"],
                m["samples"],
                m["seconds"],
                m["accuracy"],
            )
        fits.extend(fit.models)

    def finish(loop, seconds: float, error: str | None) -> dict:
        results = loop_results(loop, env, plan.starts)
        extra = {"fits": fits, "seconds": round(seconds, 3), "error": error}
        return write_evaluation(
            spec, run_dir, env, plan, results, where="agent processes", via_bus=True,
            extra=extra, policy=plan_choice(plan).label,
        )  # fmt: skip

    return {"prepare": prepare, "finish": finish}


def resolve_agent_spec(info: WorldInfo, spec: RunSpec | None) -> RunSpec:
    """The world's spec, checked against this agent's own if it was given one."""
    if spec is None:
        try:
            return spec_from_dict(info.spec, "world/info")
        except SpecError as exc:
            raise JoinError(f"the world's spec is not usable by this build: {exc}") from exc
    if spec.digest() != info.spec_digest:
        raise JoinError(
            f"this agent's spec (digest {spec.digest()}) differs from the world's "
            f"({info.spec_digest}); give both the same spec, --seed and --episodes, or start "
            "the agent without --spec to take the world's"
        )
    return spec


def run_agent(
    agent_id: int,
    run: str,
    spec: RunSpec | None,
    conf: zenoh.Config,
    runs_dir: Path,
    *,
    info_timeout: float = 120.0,
    world_timeout: float = 30.0,
) -> dict:
    keys = Keys(run)
    with open_session(conf) as session:
        links = watch_links(session, connect_endpoints(conf), alone_for=ALONE_FOR,
                            what=f"agent {agent_id}")  # fmt: skip
        log.info("agent %d: asking %s", agent_id, keys.world_info)
        info = query_one(session, keys.world_info, WorldInfo.decode, timeout=info_timeout)
        spec = resolve_agent_spec(info, spec)
        if agent_id not in info.agents:
            raise JoinError(f"agent id {agent_id} is not one of the run's {list(info.agents)}")
        robot: Robot = make_robot(
            spec, agent_id, info.action_space["n"], MultiDiscrete.from_dict(info.observation_space)
        )
        run_dir = RunDir(runs_dir / run)

        def restore(episode: int) -> Learner:
            """The learner of this agent's checkpoint after ``episode`` episodes."""
            if episode == 0:
                return make_robot(spec, agent_id, info.action_space["n"], robot.space).learner
            return load_learner(run_dir.read_snapshot(agent_id, episode))

        proc = AgentProcess(
            session,
            keys,
            robot,
            episodes=info.episodes,
            snapshot_every=spec.checkpoint_every,
            save_snapshot=run_dir.write_snapshot,
            world_timeout=world_timeout,
            restore=restore,
            replicas=spec.world.replica_count,
            evaluation=info.evaluation is not None,
            make_ask=_bus_asks(session, keys, agent_id),
        )
        try:
            settle_heap()
            stats = proc.run()
        finally:
            links.set()
            run_dir.write_stats("agent", agent_id, {**proc.stats(), "peak_rss_kib": peak_rss_kib()})
    log.info(
        "agent %d done: %d episodes, %d states, %d snapshots, drops %s",
        agent_id, stats["episodes"], stats["states"], stats["snapshots"], stats["drops"] or 0,
    )  # fmt: skip
    return stats


def _bus_asks(session, keys: Keys, agent_id: int):
    """An agent's asks of ``approximator/act`` over its own session."""
    from approximator.client import ApproximatorClient, bus_ask

    client = ApproximatorClient(session, keys)
    return lambda method, timeout: bus_ask(client, agent_id, method, timeout=timeout)


def run_approximator(
    run: str,
    conf: zenoh.Config,
    runs_dir: Path,
    stop: threading.Event | None = None,
    *,
    cache_states: int | None = None,
) -> dict:
    """The approximator service of ``run`` until ``stop`` is set or the process is signalled;
    its models, cached snapshots and stats live in ``runs_dir/run/approximator/``;
    ``cache_states``: answers kept per method (None: the default, 0: none)."""
    from approximator.cache import DEFAULT_STATES
    from approximator.service import ApproximatorService
    from approximator.store import ModelStore

    stop = stop or threading.Event()
    run_dir = RunDir(runs_dir / run)
    with open_session(conf) as session:
        service = ApproximatorService(
            session,
            Keys(run),
            ModelStore(run_dir.path / "approximator"),
            cache_states=DEFAULT_STATES if cache_states is None else cache_states,
        )
        settle_heap()  # the reloaded models and their modules: not walked by every collection
        try:
            stats = service.run(stop)
        finally:
            run_dir.write_stats(
                "approximator", 0, {**service.stats(), "peak_rss_kib": peak_rss_kib()}
            )
    log.info("approximator done: %s", stats)
    return stats


def run_viewer(
    run: str,
    conf: zenoh.Config,
    sinks,
    runs_dir: Path | None,
    *,
    ident: str,
    join_timeout: float = 120.0,
    exit_at_end: bool = True,
    stop: threading.Event | None = None,
    announce=print,
) -> dict:
    """A viewer of ``run``: its recording goes to ``sinks`` (:class:`viewer.sinks.Sinks`);
    with ``runs_dir`` it leaves ``viewer-<ident>.stats.json`` in the run directory (ticks
    drawn and missed, drops, CPU seconds, peak RSS)."""
    keys = Keys(run)
    cpu0 = time.process_time()
    bridge = None
    # the bus first: an endpoint that cannot be reached is said before Rerun is even loaded
    session = open_session(conf)
    try:
        from viewer.sinks import quiet_rerun_file_sink

        quiet_rerun_file_sink()  # before rerun is imported
        from viewer.bridge import ViewerBridge
        from viewer.sinks import finalize_recording, open_recording

        rec, notes = open_recording(run, sinks)
    except BaseException:
        session.close()
        raise
    for note in notes:
        announce(f"viewer {ident}: {note}")
    try:
        with session:
            bridge = ViewerBridge(
                session, keys, rec, ident=ident, join_timeout=join_timeout, exit_at_end=exit_at_end
            )
            bridge.run(stop)
    finally:
        rec.flush()
        rec.disconnect()
        if sinks.save is not None:
            finalize_recording(sinks.save)
        if bridge is not None and runs_dir is not None:
            stats = {
                **bridge.stats.to_dict(),
                "cpu_seconds": round(time.process_time() - cpu0, 3),
                "peak_rss_kib": peak_rss_kib(),
            }
            RunDir(runs_dir / run).write_stats("viewer", ident, stats)
    return bridge.stats.to_dict()
