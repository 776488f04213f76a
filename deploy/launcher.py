"""``wolfpack up``: a whole distributed run on this machine.

Starts a router, the world and one process per agent (and the approximator service and a
viewer when asked) as children of a :class:`deploy.supervisor.Supervisor`, streams their logs
with a ``[name]`` prefix, shows training progress from the bus (``world/episode``), stops
everything on completion or Ctrl-C, and exits non-zero naming the child that failed.  The
children are the same commands a user would start by hand on several machines, and they end
when ``up`` ends, however it ends.  ``up`` holds its run directory's lock for the whole run
(the world it starts writes under the same lock) and writes the resolved spec once, when it
creates the run; the children read it from there.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

from agents.choice import parse_choice
from agents.robot import Robot
from bus.codec import MessageError
from bus.keys import Keys
from bus.net import free_port, port_taken
from bus.run import EpisodeEnd
from bus.session import make_config, open_session, payload_bytes
from deploy.eval_report import evaluation_failure, evaluation_name
from deploy.local import build_report, write_run_report
from deploy.progress import TrainingProgress
from deploy.rundirs import claim_run
from deploy.spec import RunSpec, SpecError
from deploy.supervisor import (
    EVALUATION_FAILED,
    Child,
    ChildFailed,
    Restarts,
    Supervisor,
    child_argv,
    wait_until_listening,
)
from learner.registry import load_learner
from storage.lock import WriterLock
from storage.rundir import RunDir

__all__ = ["DEFAULT_LISTEN", "ChildFailed", "UpOptions", "report_from_run", "up"]

log = logging.getLogger("wolfpack.up")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


@dataclass(frozen=True)
class UpOptions:
    """How ``up`` runs a spec (the spec says what the run is; these, how it is served).

    ``listen``: the endpoint of the router ``up`` starts (its port must be free: ``up``
    never joins a router it did not start).  ``mode``: the Zenoh mode of world, agents and
    approximator: ``peer`` (they link directly once the router introduced them) or
    ``client`` (everything through the router, as on a robot network that only reaches it).

    ``secure``: every process gets its own certificate and Zenoh config (mutual TLS, access
    control by certificate, see :mod:`deploy.certs`), from ``certs`` (made by ``wolfpack
    certs``; its topology is the directory's) or made afresh in ``runs/<run>/certs``: with
    ``mode`` peer each process listens on its own ``tls/127.0.0.1`` port and enforces the
    rules of the identities it links to, with ``mode`` client all go through the router.

    ``approximator``: also start the approximator service (it caches the snapshots as the
    agents publish them).  ``evaluate`` (a start set, e.g. ``bottom-row``): after training,
    the world has the service fit kernel and MLP and plays every method from those starts
    with the agent processes, which ask ``approximator/act`` (``report["evaluation"]``);
    ``policy``: how they choose in it (``agents.choice``: greedy, eq. 26, sample or
    epsilon-greedy[:E]; None: greedy, or what the run was asked before when it resumes).

    ``viewer``: also start a viewer (``wolfpack viewer``) that records the run into
    ``runs/<run>/run.rrd``; the world starts once it listens, so the recording has every
    tick.  A viewer that fails never fails the run (it is reported).

    ``ros2`` (``live`` or ``bag``): also start ``wolfpack ros2 bridge``, which republishes
    the run on ROS 2 (with ``bag``: into ``runs/<run>/ros2-bag``); like the viewer, it never
    fails the run.

    ``resume``: continue the run in ``runs_dir/<run>`` from its newest checkpoint (the spec
    must be the run's own); ``overwrite``: clear a run of that name first.  Without either,
    a run name already used is refused."""

    runs_dir: Path = Path("runs")
    listen: str = DEFAULT_LISTEN
    mode: str = "peer"
    secure: bool = False
    certs: Path | None = None
    approximator: bool = True
    evaluate: str | None = None
    policy: str | None = None
    viewer: bool = False
    ros2: str | None = None
    resume: bool = False
    overwrite: bool = False
    progress: bool = True
    log_level: str = "INFO"

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client"):
            raise SpecError(f"up runs its processes as Zenoh peers or clients, not {self.mode!r}")
        if self.evaluate and not self.approximator:
            raise SpecError(
                "--evaluate needs the approximator service (it fits kernel and MLP for the "
                "evaluation): leave out --no-approximator"
            )
        if self.policy is not None:
            if not self.evaluate and not self.resume:
                raise SpecError("--policy is the evaluation's: give --evaluate too")
            try:  # a bad name fails before any process starts
                parse_choice(self.policy)
            except ValueError as exc:
                raise SpecError(str(exc)) from None
        if self.resume and self.overwrite:
            raise SpecError("--resume continues a run and --overwrite starts it again: give one")
        if self.certs is not None and not self.secure:
            raise SpecError("--certs is for a secure run: give --secure too")
        if self.log_level not in LOG_LEVELS:
            raise SpecError(f"log level {self.log_level!r} is not one of {LOG_LEVELS}")

    @classmethod
    def from_args(cls, args: argparse.Namespace, *, resume: bool) -> UpOptions:
        """The options of ``wolfpack up`` (or ``train`` without ``--local``: the same flags)."""
        return cls(
            runs_dir=args.runs_dir,
            listen=args.listen[0] if args.listen else DEFAULT_LISTEN,
            mode=args.mode,
            secure=args.secure,
            certs=args.certs,
            approximator=not args.no_approximator,
            evaluate=args.evaluate,
            policy=args.policy,
            viewer=args.viewer,
            ros2=args.ros2,
            resume=resume,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            log_level=args.child_log_level,
        )


def up(spec: RunSpec, options: UpOptions = UpOptions()) -> dict:
    """Run ``spec`` distributed on this machine as ``options`` say; returns the report (also
    written).  A resumed run with nothing left to do returns its report as it is and
    writes nothing (``report["unchanged"]`` is then True)."""
    run_dir = RunDir(options.runs_dir / spec.run.name)
    lock = claim_run(run_dir, resume=options.resume, overwrite=options.overwrite,
                     command=f"wolfpack up --run {spec.run.name}")  # fmt: skip
    try:
        return _Launch(spec, options, run_dir, lock).run()
    finally:
        lock.release()


OPTIONAL = {"viewer", "ros2-bridge"}
"""Children whose failure never fails the run (it is reported)."""


def _bridge_args(run_dir: RunDir, ros2: str) -> list[str]:
    """``wolfpack ros2 bridge``'s flags: ``--bag`` into a directory not used yet."""
    if ros2 != "bag":
        return ["--id", "ros2"]
    bag, n = run_dir.path / "ros2-bag", 1
    while bag.exists():
        n += 1
        bag = run_dir.path / f"ros2-bag-{n}"
    return ["--id", "ros2", "--bag", str(bag)]


UP_FILE = "up.json"
"""What ``up`` was asked to do after training (``evaluate``, ``policy``), so that ``--resume``
does it."""


class _Launch:
    """One ``up``: what it decided before the children start, the children, the end."""

    def __init__(self, spec: RunSpec, options: UpOptions, run_dir: RunDir, lock: WriterLock):
        self.spec, self.options, self.run_dir, self.lock = spec, options, run_dir, lock
        self.evaluate, self.policy = options.evaluate, options.policy
        self.evaluated: str | None = None  # the evaluation's file: eval-<evaluated>.json
        self.listen, self.mode = options.listen, options.mode
        self.configs: dict[str, list[str]] = {}
        self.bar = TrainingProgress(spec.run.episodes, spec.run.name) if options.progress else None
        self.write = self.bar.write if self.bar is not None else print
        self.sup = Supervisor(self.write)

    def run(self) -> dict:
        spec, run_dir = self.spec, self.run_dir
        if self.options.resume:
            self.evaluate = self.evaluate or _remembered(run_dir).get("evaluate")
            self.policy = self.policy or _remembered(run_dir).get("policy")
        self.policy = parse_choice(self.policy or "greedy").label
        if self.evaluate:  # eval-<starts>.json, eval-<starts>-<policy>.json unless greedy
            self.evaluated = evaluation_name(self.evaluate, self.policy).removeprefix("eval-")
        if self.options.resume:
            check_resumable(run_dir, spec.world.agents)
            if _nothing_left(spec, run_dir, self.evaluated):
                log.info("%s is complete: nothing to resume", run_dir.path)
                return self._unchanged()
        _check_port_free(self.listen)
        if not self.options.resume:  # this up creates the run: its spec, written once
            run_dir.write_json(UP_FILE, {"evaluate": self.evaluate, "policy": self.policy})
            run_dir.write_spec(spec.to_toml())
        self._secure()
        t0 = time.perf_counter()
        try:
            self._start()
            left = self._watch()
        finally:
            if self.bar is not None:
                self.bar.close()
            if self.options.viewer:
                _stop_viewer(self.sup, self.write)
            if self.options.ros2:
                _stop_viewer(self.sup, self.write, "ros2-bridge")
            self.sup.stop()
        restarts = {c.name: c.restarts for c in self.sup.children if c.restarts}
        if restarts:
            run_dir.write_json("restarts.json", restarts)
        extra = {"left_after_training": left} if left else {}
        return _finish(spec, run_dir, time.perf_counter() - t0, self.evaluated, extra=extra)

    def _unchanged(self) -> dict:
        report = json.loads((self.run_dir.path / "report.json").read_text())
        if self.evaluated:
            report["evaluation"] = _read_evaluation(self.spec, self.run_dir, self.evaluated)
        report["unchanged"] = True
        return report

    def _secure(self) -> None:
        """The Zenoh configs of a secure run (the certificates of a resumed one, or new)."""
        opts, certs, secure = self.options, self.options.certs, self.options.secure
        own = self.run_dir.path / "certs" / "certs.json"
        if opts.resume and certs is None and own.is_file():
            if json.loads(own.read_text()).get("topology") == "peer":
                # peers of up's own making listen on ports that were free then: new
                # certificates (and ports) for the same identities and topology
                secure, self.mode = True, "peer"
            else:
                certs = self.run_dir.path / "certs"  # resumes with its own certificates
        if secure or certs is not None:
            self.listen = _tls_endpoint(self.listen)
            self.configs = _secure_configs(self.spec, self.run_dir, self.listen, certs, self.mode)

    def _argv(self, role: str, *args: str) -> list[str]:
        return child_argv(role, *args, *self.configs.get(role, []),
                          log_level=self.options.log_level)  # fmt: skip

    def _start(self) -> None:
        spec, run, sup = self.spec, self.spec.run.name, self.sup
        connect = _connect_endpoint(self.listen)
        runs_dir = str(self.options.runs_dir)
        common = ["--run", run, "--runs-dir", runs_dir, "--connect", connect]
        if self.mode == "client" and not self.configs:  # a secure run's configs say
            common += ["--mode", "client"]
        router = sup.start("router", self._argv("router", "--listen", self.listen, "--run", run,
                                                "--runs-dir", runs_dir))  # fmt: skip
        wait_until_listening(router, connect, 15.0)
        if self.options.approximator:
            sup.start("approximator", self._argv("approximator", *common))
        if self.options.viewer:
            argv = self._argv("viewer", "--id", "0", "--save", str(self.run_dir.path / "run.rrd"),
                              "--no-exit-at-end", *common)  # fmt: skip
            _wait_for_viewer(sup.start("viewer", argv), connect, Keys(run), self.configs,
                             self.write)  # fmt: skip
        if self.options.ros2:
            argv = child_argv("ros2", "bridge", *_bridge_args(self.run_dir, self.options.ros2),
                              "--run", run, "--connect", connect,
                              log_level=self.options.log_level)  # fmt: skip
            bridge = sup.start("ros2-bridge", argv)
            _wait_for_viewer(bridge, connect, Keys(run), {}, self.write, ident="ros2")
        spec_file = str(self.run_dir.path / "spec.toml")
        world = ["--spec", spec_file, *common]
        world += ["--resume"] if self.options.resume else []
        world += ["--evaluate", self.evaluate, "--policy", self.policy] if self.evaluate else []
        # the world writes the run directory under up's lock, handed down to it
        sup.start("world", self._argv("world", *world), pass_fds=[self.lock.fd],
                  env=self.lock.handed_down())  # fmt: skip
        for i in range(spec.world.agents):
            argv = child_argv("agent", "--id", str(i), "--spec", spec_file, *common,
                              *self.configs.get(f"agent-{i}", []),
                              log_level=self.options.log_level)  # fmt: skip
            sup.start(f"agent-{i}", argv)
        self.connect = connect

    def _watch(self) -> dict[str, int]:
        """Until every worker (world, agents) has exited, restarting what crashed; returns
        the agents that left after training (not restarted)."""
        spec, sup = self.spec, self.sup
        workers = {"world"} | {f"agent-{i}" for i in range(spec.world.agents)}
        viewer_conf = self.configs.get("viewer", [None, None])[1]
        with _Progress(self.connect, Keys(spec.run.name), self.bar, viewer_conf) as watch:
            rules = Restarts(
                spec.supervision.restarts, spec.supervision.backoff, self.write,
                over=lambda: watch.final_seen or _training_complete(spec, self.run_dir),
            )  # fmt: skip

            def watched(among: set[str]) -> set[str]:
                # not the viewer (it never fails a run), nor what left after training, nor a
                # world whose evaluation failed (training is over; the report says why)
                world = sup.children[[c.name for c in sup.children].index("world")]
                done = {"world"} if world.returncode == EVALUATION_FAILED else set()
                return among - OPTIONAL - set(rules.left) - done

            while not sup.all_exited(workers):
                bad = sup.failed(watched({c.name for c in sup.children}))
                if bad is not None:
                    rules.handle(sup, bad)
                time.sleep(0.1)
            while (bad := sup.failed(watched(workers))) is not None:
                if not (bad.name.startswith("agent-") and rules.over()):
                    raise ChildFailed(f"{bad.name} exited with code {bad.returncode}")
                rules.handle(sup, bad)  # not restarted: recorded
        return rules.left


def _connect_endpoint(listen: str) -> str:
    """Where local children connect for a router listening on ``listen``."""
    proto, _, addr = listen.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", ""):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def _check_port_free(listen: str) -> None:
    """``up`` starts its own router: SpecError if something listens on its port already
    (another run's router, say), rather than running on what answers there."""
    _, _, addr = listen.partition("/")
    host, _, port = addr.rpartition(":")
    if not port.isdigit() or int(port) == 0:
        return
    host = host.strip("[]")
    probe = "127.0.0.1" if host in ("0.0.0.0", "") else "::1" if host == "::" else host
    if port_taken(int(port), probe):
        raise SpecError(
            f"{listen} is taken: something listens there already (another run's router?); up "
            "starts a router of its own: give --listen with a free port, or stop what listens"
        )


def _remembered(run_dir: RunDir) -> dict:
    p = run_dir.path / UP_FILE
    try:
        return json.loads(p.read_text()) if p.is_file() else {}
    except ValueError as exc:
        raise ValueError(f"{p}: not a wolfpack up record ({exc})") from None


def _training_complete(spec: RunSpec, run_dir: RunDir) -> bool:
    """The world recorded the checkpoint of the run's end: every agent's final snapshot is on
    disk, so nothing of training is lost if a process goes now."""
    try:
        return spec.run.episodes in run_dir.read_checkpoints()
    except (OSError, ValueError):
        return False


def _local_complete(spec: RunSpec, run_dir: RunDir) -> bool:
    """A finished ``train --local`` run (its report says so; it keeps no world checkpoints)."""
    try:
        report = json.loads((run_dir.path / "report.json").read_text())
    except (OSError, ValueError):
        return False
    return report.get("mode") == "local" and report.get("episodes") == spec.run.episodes


def _nothing_left(spec: RunSpec, run_dir: RunDir, evaluate: str | None) -> bool:
    """Training is over, the evaluation asked for is written (and did not fail: a resume
    plays a failed one again), and so is the report."""
    trained = _training_complete(spec, run_dir) or _local_complete(spec, run_dir)
    return trained and _evaluated(run_dir, evaluate) and (run_dir.path / "report.json").is_file()


def _evaluated(run_dir: RunDir, starts: str | None) -> bool:
    if not starts:
        return True
    try:
        ev = json.loads((run_dir.path / f"eval-{starts}.json").read_text())
    except (OSError, ValueError):
        return False
    return evaluation_failure(ev) is None


def _finish(spec: RunSpec, run_dir: RunDir, seconds: float, evaluate, *, extra=None) -> dict:
    """The report of the run as its processes left it on disk (also written)."""
    report = report_from_run(spec, run_dir, seconds)
    report.update(extra or {})
    if evaluate:
        report["evaluation"] = _read_evaluation(spec, run_dir, evaluate)
    run_dir.write_json("report.json", report)
    write_run_report(run_dir, spec.world.build(spec.world_seed()))
    return report


def _wait_for_viewer(
    child: Child, connect: str, keys: Keys, configs, write, timeout=60.0, ident="0"
):
    """Until the viewer announces ``alive/viewer/<ident>`` (it then listens to the run; the
    ROS 2 bridge is viewer ``ros2``), or ``timeout``; a viewer that dies or is slow is
    reported and the run goes on."""
    conf_file = configs.get("viewer", [None, None])[1]
    # a client of the router even with a peer config (which would listen on the viewer's port)
    conf = make_config(conf_file, mode="client", connect=[connect])
    deadline = time.monotonic() + timeout
    with open_session(conf) as session:
        while time.monotonic() < deadline:
            if child.proc.poll() is not None:
                write(f"wolfpack up: the {child.name} exited with code {child.proc.returncode}; "
                      "the run goes on without it")  # fmt: skip
                return
            if any(r.ok is not None for r in session.liveliness().get(keys.alive("viewer", ident),
                                                                       timeout=1.0)):  # fmt: skip
                return
            time.sleep(0.1)
    write(f"wolfpack up: the {child.name} is not ready after {timeout:.0f}s; the run goes on")


def _stop_viewer(sup: Supervisor, write, name: str = "viewer", timeout: float = 60.0) -> None:
    """SIGTERM the viewer (or the ROS 2 bridge) first (it draws what has arrived and closes
    the recording), while the router still carries its last messages; report it if it
    failed."""
    code = sup.stop_one(name, timeout)
    if code not in (0, None):
        write(f"wolfpack up: the {name} exited with code {code} (the run is not affected)")


def _read_evaluation(spec: RunSpec, run_dir: RunDir, starts: str) -> dict:
    """The evaluation the world played after training (``eval-<starts>.json``; ``starts``
    is the file's stem, its policy's name included unless greedy), with its table."""
    from deploy.eval_report import format_table

    path = run_dir.path / f"eval-{starts}.json"
    try:
        ev = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ChildFailed(f"the world left no evaluation ({path}: {exc})") from None
    title = (f"evaluation of {spec.run.name} from {ev['n_starts']} {ev['starts']} starts "
             f"({ev.get('policy', 'greedy')} Q-tables, approximator where a table does not know "
             f"the state: {ev['ask']}; {ev['robots']})")  # fmt: skip
    ev["table"] = format_table(ev["methods"], title)
    png = run_dir.path / f"eval-{starts}.png"
    if png.is_file():
        ev["png"] = str(png)
    if ev.get("error"):
        ev["table"] += f"\n  the evaluation stopped early: {ev['error']}"
    failed = evaluation_failure(ev)
    if failed:
        ev["table"] = f"EVALUATION FAILED: {failed}\n{ev['table']}"
    return ev


def check_resumable(run_dir: RunDir, agents: int) -> None:
    """Before anything starts: the world's checkpoint file and every agent's snapshot of the
    newest checkpoint (all on this machine under ``up``) are readable; an error names the
    file and the field."""
    cps = run_dir.read_checkpoints()
    if cps:
        newest = max(cps)
        for i in range(agents):
            run_dir.read_snapshot(i, newest)
    log.info("resuming %s from %s", run_dir.path,
             f"the checkpoint after episode {max(cps)}" if cps else "its start")  # fmt: skip


def report_from_run(spec: RunSpec, run_dir: RunDir, seconds: float) -> dict:
    """The report of a finished distributed run, from what its processes left on disk;
    ``seconds``: the wall clock of this ``up``.  Training speed and the bus figures are
    those of every world process the run had (``whole_run`` of the world's stats: a resumed
    or restarted run's too), not of this ``up`` alone."""
    env = spec.world.build(spec.world_seed())
    robots = [
        Robot(i, load_learner(run_dir.read_snapshot(i)), env.observation_space)
        for i in range(spec.world.agents)
    ]
    records = run_dir.read_episodes()
    steps = sum(r["steps"] for r in records)
    world_stats = run_dir.path / "world-0.stats.json"
    stats = json.loads(world_stats.read_text()) if world_stats.is_file() else None
    bus = (stats.get("whole_run") or stats) if stats else None
    if bus is not None:
        bus = {k: v for k, v in bus.items() if k != "latency_histogram"}
    # training speed over the worlds' serving time, not the whole of ``up`` (start-up,
    # joining, fits, evaluation)
    training_seconds = (bus.get("seconds") if bus else None) or seconds
    report = build_report(spec, env, robots, records, steps, training_seconds, mode="distributed")
    report["wall_seconds"] = round(seconds, 3)
    if bus is not None:
        report["bus"] = bus
    return report


def _tls_endpoint(listen: str) -> str:
    """``listen`` as a TLS endpoint (a secure run listens on TLS only)."""
    proto, sep, addr = listen.partition("/")
    if not sep or proto not in ("tcp", "tls"):
        raise ValueError(f"a secure run listens on tls/HOST:PORT, got {listen!r}")
    return f"tls/{addr}"


def _secure_configs(
    spec: RunSpec, run_dir: RunDir, listen: str, certs: Path | None, mode: str = "peer"
) -> dict[str, list[str]]:
    """``--zenoh-config FILE`` flags of every identity of a secure run: with ``mode`` peer,
    each identity a peer on its own free ``tls/127.0.0.1`` port."""
    from deploy.certs import check_certs, identity_names, make_certs

    agents = range(spec.world.agents)
    if certs is None:
        peers = None
        if mode == "peer":
            peers = {i: f"tls/127.0.0.1:{free_port()}" for i in identity_names(agents)[1:]}
        paths = make_certs(
            spec.run.name, run_dir.path / "certs", agents=agents, router_endpoint=listen,
            peers=peers, overwrite=True,
        )  # fmt: skip
        log.info("secure run (%s topology): certificates and Zenoh configs in %s", mode,
                 run_dir.path / "certs")  # fmt: skip
    else:
        paths = check_certs(certs, spec.run.name, identity_names(agents))
    return {ident: ["--zenoh-config", str(p)] for ident, p in paths.items()}


class _Progress:
    """Follows ``world/episode`` on the bus to drive the progress bar."""

    def __init__(
        self, connect: str, keys: Keys, bar: TrainingProgress | None, config: str | None = None
    ) -> None:
        self.connect, self.keys, self.bar, self.config = connect, keys, bar, config
        self._session = None
        self.final_seen = False  # the world announced the run's last episode

    def __enter__(self) -> _Progress:
        conf = make_config(self.config, mode="client", connect=[self.connect])
        self._session = open_session(conf)
        self._session.declare_subscriber(self.keys.world_episode, self._on_episode)
        return self

    def _on_episode(self, sample) -> None:
        try:
            msg = EpisodeEnd.decode(payload_bytes(sample))
        except MessageError:
            return
        if msg.final:
            self.final_seen = True
        if self.bar is not None:
            self.bar.episode(msg.steps, msg.returns, msg.delivered)

    def __exit__(self, *exc: object) -> None:
        if self._session is not None:
            self._session.close()
