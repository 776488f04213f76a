"""``wolfpack up``: a whole distributed run on this machine.

Starts a router, the world and one process per agent as children, streams their logs with
a ``[name]`` prefix, shows training progress from the bus (``world/episode``), stops
everything on completion or Ctrl-C, and exits non-zero naming the child that failed.  The
children are the same commands a user would start by hand on several machines.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from agents.robot import Robot
from bus.codec import MessageError
from bus.keys import Keys
from bus.net import free_port, wait_for_port
from bus.run import EpisodeEnd
from bus.session import make_config, open_session, payload_bytes
from deploy.eval_report import evaluation_failure
from deploy.local import build_report, write_run_report
from deploy.progress import TrainingProgress
from deploy.spec import RunSpec
from learner.registry import load_learner
from storage.rundir import RunDir

log = logging.getLogger("wolfpack.up")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


class ChildFailed(RuntimeError):
    pass


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    tail: deque = field(default_factory=lambda: deque(maxlen=30))
    reader: threading.Thread | None = None
    restarts: int = 0


def _connect_endpoint(listen: str) -> str:
    """Where local children connect for a router listening on ``listen``."""
    proto, _, addr = listen.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", ""):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def _wait_for_port(endpoint: str, timeout: float, child: Child) -> None:
    _, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")

    def exited() -> int | None:
        return child.proc.poll() if child.proc is not None else None

    try:
        wait_for_port(int(port), host=host.strip("[]"), timeout=timeout, exited=exited)
    except ChildProcessError:
        raise ChildFailed(f"{child.name} exited with code {child.proc.returncode}") from None
    except TimeoutError:
        raise ChildFailed(f"{child.name} is not listening on {endpoint} after {timeout}s") from None


class Supervisor:
    """Child processes with prefixed log streaming and clean shutdown."""

    def __init__(self, write=print) -> None:
        self.children: list[Child] = []
        self._write = write
        self._lock = threading.Lock()

    def start(self, name: str, argv: list[str]) -> Child:
        child = Child(name, argv)
        self._spawn(child)
        self.children.append(child)
        return child

    def restart(self, child: Child, argv: list[str]) -> None:
        """Start ``child`` again (it has exited), with ``argv``."""
        if child.reader is not None:
            child.reader.join(timeout=2.0)
        child.argv = argv
        child.restarts += 1
        self._spawn(child)

    def _spawn(self, child: Child) -> None:
        argv = child.argv
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        child.proc = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            env=env,
        )
        child.reader = threading.Thread(target=self._pump, args=(child,), daemon=True)
        child.reader.start()

    def _pump(self, child: Child) -> None:
        assert child.proc is not None and child.proc.stdout is not None
        for line in child.proc.stdout:
            line = line.rstrip("\n")
            child.tail.append(line)
            with self._lock:
                self._write(f"[{child.name}] {line}")

    def failed(self, names: set[str] | None = None) -> Child | None:
        for c in self.children:
            if names is not None and c.name not in names:
                continue
            rc = c.proc.poll() if c.proc else None
            if rc is not None and rc != 0:
                return c
        return None

    def all_exited(self, names: set[str]) -> bool:
        return all(c.proc.poll() is not None for c in self.children if c.name in names)

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM every live child, SIGKILL what is still alive after ``timeout``."""
        live = [c for c in self.children if c.proc and c.proc.poll() is None]
        for c in live:
            c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for c in live:
            try:
                c.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._write(f"[{c.name}] did not stop in {timeout}s; killing it")
                c.proc.kill()
                c.proc.wait()
        for c in self.children:
            if c.reader is not None:
                c.reader.join(timeout=2.0)


def child_argv(role: str, *args: str, log_level: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", "--log-level", log_level, role, *args]


def up(
    spec: RunSpec,
    runs_dir: Path,
    *,
    listen: str = DEFAULT_LISTEN,
    progress: bool = True,
    log_level: str = "INFO",
    secure: bool = False,
    certs: Path | None = None,
    approximator: bool = True,
    evaluate: str | None = None,
    resume: bool = False,
    mode: str = "peer",
    viewer: bool = False,
    ros2: str | None = None,
) -> dict:
    """Run ``spec`` distributed on this machine; returns the report (also written).

    ``mode``: the Zenoh mode of world, agents and approximator: ``peer`` (they link directly
    once the router introduced them) or ``client`` (everything through the router, as on a
    robot network that only reaches the router).

    ``secure``: every process gets its own certificate and Zenoh config (mutual TLS, access
    control by certificate, see :mod:`deploy.certs`), from ``certs`` (made by ``wolfpack
    certs``; its topology is the directory's) or made afresh in ``runs/<run>/certs``: with
    ``mode`` peer each process listens on its own ``tls/127.0.0.1`` port and enforces the
    rules of the identities it links to, with ``mode`` client all go through the router.

    ``approximator``: also start the approximator service (it caches the snapshots as the
    agents publish them).  ``evaluate`` (a start set, e.g. ``bottom-row``): after training,
    the world has the service fit kernel and MLP and plays every method from those starts
    with the agent processes, which ask ``approximator/act`` (``report["evaluation"]``).

    ``viewer``: also start a viewer (``wolfpack viewer``) that records the run into
    ``runs/<run>/run.rrd``; the world starts once it listens, so the recording has every tick.
    A viewer that fails never fails the run (it is reported).

    ``ros2`` (``live`` or ``bag``): also start ``wolfpack ros2 bridge``, which republishes
    the run on ROS 2 (with ``bag``: into ``runs/<run>/ros2-bag``); like the viewer, it never
    fails the run."""
    run = spec.run.name
    run_dir = RunDir(runs_dir / run)
    if resume:
        evaluate = evaluate or _remembered(run_dir).get("evaluate")
    else:
        run_dir.write_json(UP_FILE, {"evaluate": evaluate})
    run_dir.write_spec(spec.to_toml())
    spec_file = str(run_dir.path / "spec.toml")
    configs: dict[str, list[str]] = {}
    if resume:
        check_resumable(run_dir, spec.world.agents)
        if _nothing_left(spec, run_dir, evaluate):
            log.info("%s is complete: nothing to resume", run_dir.path)
            return _finish(spec, run_dir, 0.0, evaluate, restarted=True)
    own = run_dir.path / "certs" / "certs.json"
    if resume and certs is None and own.is_file():
        if json.loads(own.read_text()).get("topology") == "peer":
            # peers of up's own making listen on ports that were free then: new certificates
            # (and ports) for the same identities and topology
            secure, mode = True, "peer"
        else:
            certs = run_dir.path / "certs"  # a secure run resumes with its own certificates
    if secure or certs is not None:
        listen = _tls_endpoint(listen)
        configs = _secure_configs(spec, run_dir, listen, certs, mode)
    connect = _connect_endpoint(listen)
    if mode not in ("peer", "client"):
        raise ValueError(f"up runs its processes as Zenoh peers or clients, not {mode!r}")
    common = ["--run", run, "--runs-dir", str(runs_dir), "--connect", connect]
    if mode == "client" and not configs:  # a secure run's configs give their own mode
        common += ["--mode", "client"]

    def conf(identity: str) -> list[str]:
        return configs.get(identity, [])

    bar = TrainingProgress(spec.run.episodes, spec.run.name) if progress else None
    write = bar.write if bar is not None else print
    sup = Supervisor(write)
    t0 = time.perf_counter()
    try:
        router = sup.start(
            "router",
            child_argv(
                "router",
                "--listen",
                listen,
                "--run",
                run,
                "--runs-dir",
                str(runs_dir),
                *conf("router"),
                log_level=log_level,
            ),
        )
        _wait_for_port(connect, 15.0, router)
        if approximator or evaluate:
            argv = child_argv("approximator", *common, *conf("approximator"), log_level=log_level)
            sup.start("approximator", argv)
        resuming = ["--resume"] if resume else []
        if viewer:
            argv = child_argv(
                "viewer", "--id", "0", "--save", str(run_dir.path / "run.rrd"), "--no-exit-at-end",
                *common, *conf("viewer"), log_level=log_level,
            )  # fmt: skip
            _wait_for_viewer(sup.start("viewer", argv), connect, Keys(run), configs, write)
        if ros2:
            argv = child_argv("ros2", "bridge", *_bridge_args(run_dir, ros2), "--run", run,
                              "--connect", connect, log_level=log_level)  # fmt: skip
            bridge = sup.start("ros2-bridge", argv)
            _wait_for_viewer(bridge, connect, Keys(run), {}, write, ident="ros2")
        evaluating = ["--evaluate", evaluate] if evaluate else []
        sup.start("world", child_argv("world", "--spec", spec_file, *common, *conf("world"),
                                      *resuming, *evaluating, log_level=log_level))  # fmt: skip
        for i in range(spec.world.agents):
            sup.start(
                f"agent-{i}",
                child_argv("agent", "--id", str(i), "--spec", spec_file, *common,
                           *conf(f"agent-{i}"), log_level=log_level),
            )  # fmt: skip
        workers = {"world"} | {f"agent-{i}" for i in range(spec.world.agents)}
        viewer_conf = configs.get("viewer", [None, None])[1]
        left: dict[str, int] = {}  # workers that exited after training was over
        with _Progress(connect, Keys(run), bar, viewer_conf) as watch:

            def over() -> bool:
                return watch.final_seen or _training_complete(spec, run_dir)

            while not sup.all_exited(workers):
                bad = sup.failed({c.name for c in sup.children} - OPTIONAL - set(left))
                if bad is not None:
                    _restart_or_fail(sup, bad, spec, write, over, left)
                time.sleep(0.1)
            while (bad := sup.failed(workers - set(left))) is not None:
                if not (bad.name.startswith("agent-") and over()):
                    raise ChildFailed(f"{bad.name} exited with code {bad.proc.returncode}")
                _restart_or_fail(sup, bad, spec, write, over, left)  # not restarted: recorded
    finally:
        if bar is not None:
            bar.close()
        if viewer:
            _stop_viewer(sup, write)
        if ros2:
            _stop_viewer(sup, write, "ros2-bridge")
        sup.stop()
    restarts = {c.name: c.restarts for c in sup.children if c.restarts}
    if restarts:
        run_dir.write_json("restarts.json", restarts)
    extra = {"left_after_training": left} if left else {}
    return _finish(spec, run_dir, time.perf_counter() - t0, evaluate,
                   restarted=bool(restarts) or resume, extra=extra)  # fmt: skip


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
"""What ``up`` was asked to do after training (``evaluate``), so that ``--resume`` does it."""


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


def _nothing_left(spec: RunSpec, run_dir: RunDir, evaluate: str | None) -> bool:
    return _training_complete(spec, run_dir) and (
        not evaluate or (run_dir.path / f"eval-{evaluate}.json").is_file()
    )


def _finish(
    spec: RunSpec, run_dir: RunDir, seconds: float, evaluate, *, restarted, extra=None
) -> dict:
    """The report of the run as its processes left it on disk (also written)."""
    report = report_from_run(spec, run_dir, seconds, whole_run_served=not restarted)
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
                write(f"wolfpack up: the viewer exited with code {child.proc.returncode}; "
                      "the run goes on without it")  # fmt: skip
                return
            if any(r.ok is not None for r in session.liveliness().get(keys.alive("viewer", ident),
                                                                       timeout=1.0)):  # fmt: skip
                return
            time.sleep(0.1)
    write(f"wolfpack up: the viewer is not ready after {timeout:.0f}s; the run goes on")


def _stop_viewer(sup: Supervisor, write, name: str = "viewer", timeout: float = 60.0) -> None:
    """SIGTERM the viewer (or the ROS 2 bridge) first (it draws what has arrived and closes
    the recording), while the router still carries its last messages; report it if it
    failed."""
    for c in sup.children:
        if c.name != name or c.proc is None:
            continue
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
            try:
                c.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                write(f"[{name}] did not stop in {timeout:.0f}s; killing it")
                c.proc.kill()
                c.proc.wait()
        if c.proc.returncode not in (0, None):
            write(f"wolfpack up: the {name} exited with code {c.proc.returncode} "
                  "(the run is not affected)")  # fmt: skip


def _read_evaluation(spec: RunSpec, run_dir: RunDir, starts: str) -> dict:
    """The evaluation the world played after training (``eval-<starts>.json``), with its
    table."""
    from deploy.eval_report import format_table

    path = run_dir.path / f"eval-{starts}.json"
    try:
        ev = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ChildFailed(f"the world left no evaluation ({path}: {exc})") from None
    title = (f"evaluation of {spec.run.name} from {ev['n_starts']} {starts} starts (greedy "
             f"Q-tables, approximator where a table does not know the state: {ev['ask']}; "
             f"{ev['robots']})")  # fmt: skip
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


def _restart_or_fail(
    sup: Supervisor, child: Child, spec: RunSpec, write, over=lambda: False, left=None
) -> None:
    """Restart a crashed child (the world resumes from its newest checkpoint and rolls the
    agents back to it; a restarted agent rejoins and the world rolls back), at most
    ``supervision.restarts`` times each, after ``backoff`` seconds doubled each time.

    Not an agent that exits once training is over (``over()``): its final snapshot is on
    disk, and a new process cannot take up the evaluation in its place (the world ends the
    evaluation with an error when an agent leaves it); it is recorded in ``left``."""
    code = child.proc.returncode
    if child.name.startswith("agent-") and left is not None and over():
        write(f"[{child.name}] exited with code {code} after the run's last episode; not "
              "restarted (its final snapshot is on disk)")  # fmt: skip
        left[child.name] = code
        return
    limit = spec.supervision.restarts
    if child.restarts >= limit or code == 2:  # 2: bad input or usage, a restart cannot help
        raise ChildFailed(
            f"{child.name} exited with code {code}"
            + (f" after {child.restarts} restarts" if limit else "")
            + "; its last lines:\n"
            + "\n".join(f"  {line}" for line in child.tail)
        )
    delay = spec.supervision.backoff * 2**child.restarts
    write(f"[{child.name}] exited with code {code}; restart {child.restarts + 1}/{limit} "
          f"in {delay:.1f}s")  # fmt: skip
    time.sleep(delay)
    if child.name.startswith("agent-") and left is not None and over():
        write(f"[{child.name}] not restarted after all: the run's last episode is over")
        left[child.name] = code
        return
    argv = child.argv
    if child.name == "world" and "--resume" not in argv:
        argv = [*argv, "--resume"]
    sup.restart(child, argv)


def report_from_run(
    spec: RunSpec, run_dir: RunDir, seconds: float, *, whole_run_served: bool = True
) -> dict:
    """The report of a finished distributed run, from what its processes left on disk;
    ``seconds``: the wall clock of the whole ``up``; ``whole_run_served``: one world process
    served every tick (no restart, no resume), so its stats time the training."""
    env = spec.world.build(spec.world_seed())
    robots = [
        Robot(i, load_learner(run_dir.read_snapshot(i)), env.observation_space)
        for i in range(spec.world.agents)
    ]
    records = run_dir.read_episodes()
    steps = sum(r["steps"] for r in records)
    world_stats = run_dir.path / "world-0.stats.json"
    bus = json.loads(world_stats.read_text()) if world_stats.is_file() else None
    # training speed over the world's serving time, not the whole of ``up`` (start-up,
    # joining, fits, evaluation), unless that world's stats do not cover every tick
    serving = bus.get("seconds") if bus and whole_run_served else None
    training_seconds = serving or seconds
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
            peers=peers,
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
