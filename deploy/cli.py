"""The ``wolfpack`` command line.

Every command has ``--help``.  ``wolfpack train --local`` trains in one process;
``wolfpack up`` runs the same spec distributed over Zenoh on this machine (router, world and
one process per agent); ``wolfpack router|world|agent`` start one piece each, for runs that
span machines.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from importlib import resources
from pathlib import Path

from deploy.spec import RunSpec, SpecError, check_run_name, load_spec

log = logging.getLogger("wolfpack")

DEFAULT_SPEC = "grid-paper"


def resolve_spec_path(name_or_path: str) -> Path:
    """A spec by path, or a built-in one by name (``grid-paper``)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix != ".toml":
        res = resources.files("deploy") / "specs" / f"{name_or_path}.toml"
        if res.is_file():
            return Path(str(res))
    raise SpecError(
        f"spec not found: {name_or_path} (give a path or a built-in name: "
        f"{', '.join(builtin_specs())})"
    )


def builtin_specs() -> list[str]:
    d = resources.files("deploy") / "specs"
    return sorted(p.name.removesuffix(".toml") for p in d.iterdir() if p.name.endswith(".toml"))


def spec_from_args(args: argparse.Namespace, *, dated: bool) -> RunSpec:
    """Load ``--spec`` and apply ``--seed``, ``--episodes`` and ``--run``.  Without ``--run``
    the run is named after the spec, with the date and time appended if ``dated``."""
    spec = load_spec(resolve_spec_path(args.spec))
    name = args.run
    if name is None:
        name = spec.run.name + (time.strftime("-%Y%m%d-%H%M%S") if dated else "")
    try:
        check_run_name(name)
    except ValueError as exc:
        raise SpecError(str(exc)) from exc
    return spec.with_overrides(seed=args.seed, episodes=args.episodes, name=name)


def _add_spec_args(
    p: argparse.ArgumentParser, *, dated: bool, spec_default: str | None = DEFAULT_SPEC
) -> None:
    if spec_default is None:
        spec_help = "run spec (TOML path or built-in name), checked against the world's "
        spec_help += "(default: take the world's)"
    else:
        spec_help = f"run spec: a TOML path or a built-in name (default {spec_default})"
    p.add_argument("--spec", default=spec_default, help=spec_help)
    p.add_argument("--seed", type=int, help="override the spec's run.seed")
    p.add_argument("--episodes", type=int, help="override the spec's run.episodes")
    p.add_argument(
        "--run",
        metavar="NAME",
        help="run name: the Zenoh prefix wolfpack/<NAME> and the directory "
        "runs/<NAME> (default: the spec's name" + (" plus date and time)" if dated else ")"),
    )
    p.add_argument(
        "--runs-dir", default="runs", type=Path, help="where run directories go (default ./runs)"
    )


def _seconds(p: argparse.ArgumentParser, flag: str, default: float, what: str) -> None:
    p.add_argument(flag, type=float, default=float(default), metavar="SECONDS",
                   help=f"seconds {what} (default {default:g})")  # fmt: skip


# -- commands --------------------------------------------------------------------------------
def cmd_train(args: argparse.Namespace) -> int:
    if not args.local:
        return up_from_args(args)
    from deploy.local import train_local
    from deploy.report import format_report
    from storage.rundir import RunDir

    spec = spec_from_args(args, dated=True)
    run_dir = RunDir(args.runs_dir / spec.run.name)
    log.info("training %s in-process -> %s", spec.run.name, run_dir.path)
    result = train_local(spec, run_dir, progress=not args.no_progress)
    print(format_report(result.report, spec.world.build(spec.world_seed())))
    print(f"  run directory            {run_dir.path}")
    if (run_dir.path / "report.md").is_file():
        print(f"  report                   {run_dir.path / 'report.md'}")
    return 0


def cmd_up(args: argparse.Namespace) -> int:
    return up_from_args(args)


def up_from_args(args: argparse.Namespace) -> int:
    from deploy.evaluation import evaluation_failure
    from deploy.launcher import DEFAULT_LISTEN, ChildFailed, up
    from deploy.report import format_report
    from storage.rundir import RunDir

    resume = getattr(args, "resume", None)
    if resume is not None:
        # the run's own resolved spec; its name is the directory's
        spec = load_spec(resume / "spec.toml")
        if spec.run.name != resume.name:
            raise ValueError(f"{resume / 'spec.toml'}: run.name = {spec.run.name!r}, but the "
                             f"run directory is {resume.name!r}")  # fmt: skip
        args.runs_dir = resume.parent
    else:
        spec = spec_from_args(args, dated=True)
    listen = args.listen[0] if getattr(args, "listen", None) else DEFAULT_LISTEN
    try:
        report = up(
            spec,
            args.runs_dir,
            listen=listen,
            progress=not getattr(args, "no_progress", False),
            log_level=getattr(args, "child_log_level", "INFO"),
            secure=getattr(args, "secure", False),
            certs=getattr(args, "certs", None),
            approximator=not getattr(args, "no_approximator", False),
            viewer=getattr(args, "viewer", False),
            evaluate=getattr(args, "evaluate", None),
            resume=resume is not None,
            mode=getattr(args, "mode", None) or "peer",
        )
    except ChildFailed as exc:
        print(f"wolfpack up: {exc}", file=sys.stderr)
        return 1
    print(format_report(report, spec.world.build(spec.world_seed())))
    bus = report.get("bus", {})
    if bus:
        lat = bus["tick_latency_us"]
        print(
            f"  bus                      {bus['ticks_per_second']:,.0f} ticks/s, tick latency "
            f"p50 {lat['p50']} us, p99 {lat['p99']} us, {bus['resends']} resends, "
            f"{sum(bus['drops'].values())} drops"
        )
    ev = report.get("evaluation")
    if ev is not None:
        print(ev["table"])
        if "png" in ev:
            print(f"  paths drawn in {ev['png']}")
    run_path = RunDir(args.runs_dir / spec.run.name).path
    print(f"  run directory            {run_path}")
    if (run_path / "report.md").is_file():
        print(f"  report                   {run_path / 'report.md'}")
    failed = evaluation_failure(ev) if ev is not None else None
    if failed:
        print(f"wolfpack up: the evaluation failed: {failed}", file=sys.stderr)
        return 1
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    from bus.session import config_from_args
    from deploy.nodes import run_router

    if not args.listen and args.zenoh_config is None:  # a config file says where it listens
        args.listen = ["tcp/0.0.0.0:7447"]
    run_router(config_from_args(args), args.run, args.runs_dir)
    return 0


def cmd_world(args: argparse.Namespace) -> int:
    from bus.session import config_from_args
    from deploy.nodes import run_world

    spec = spec_from_args(args, dated=False)
    run_world(
        spec,
        config_from_args(args),
        args.runs_dir,
        resend_after=args.resend_after,
        join_timeout=args.join_timeout,
        agent_timeout=args.agent_timeout,
        resume=args.resume,
        history_limit=args.history_episodes,
        evaluate=args.evaluate,
    )
    return 0


def cmd_agent(args: argparse.Namespace) -> int:
    from bus.session import config_from_args
    from deploy.nodes import run_agent

    if args.spec is None:
        if args.run is None:
            raise SpecError("give --run NAME (the world's run) or --spec")
        spec, run = None, args.run
    else:
        spec = spec_from_args(args, dated=False)
        run = spec.run.name
    run_agent(
        args.id,
        run,
        spec,
        config_from_args(args),
        args.runs_dir,
        info_timeout=args.join_timeout,
        world_timeout=args.world_timeout,
    )
    return 0


def cmd_certs(args: argparse.Namespace) -> int:
    from deploy.certs import make_certs

    check_run_name(args.run)
    agents = range(args.agents)
    hosts = args.host or ["localhost", "127.0.0.1"]
    paths = make_certs(
        args.run, args.out, agents=agents, hosts=hosts, router_endpoint=args.endpoint,
        days=args.days,
    )  # fmt: skip
    print(f"CA and {len(paths)} identities of run {args.run} in {args.out}:")
    for ident, p in paths.items():
        print(f"  {ident:<14} {p}")
    print(f"keep {args.out / 'ca.key'} off the robots; copy each host only its own .json5")
    return 0


def cmd_approximator(args: argparse.Namespace) -> int:
    from bus.session import config_from_args
    from deploy.nodes import run_approximator

    check_run_name(args.run)
    run_approximator(args.run, config_from_args(args), args.runs_dir)
    return 0


def cmd_viewer(args: argparse.Namespace) -> int:
    import json
    import os
    import threading

    from bus.session import config_from_args
    from deploy.nodes import run_viewer
    from viewer.sinks import Sinks

    check_run_name(args.run)
    serve_web = args.serve_web or (args.save is None and not args.connect_viewer)
    sinks = Sinks(
        save=args.save, serve_web=serve_web, web_port=args.web_port, grpc_port=args.grpc_port,
        connect=tuple(args.connect_viewer), memory_limit=args.memory_limit,
    )  # fmt: skip
    exit_at_end = args.exit_at_end if args.exit_at_end is not None else not serve_web
    conf = config_from_args(args)
    if args.lease > 0:  # how soon a router gives up on this viewer if it stops answering
        conf.insert_json5("transport/link/tx/lease", json.dumps(round(args.lease * 1000)))
    ident = args.id or str(os.getpid())
    stop = threading.Event()

    def graceful(signum, frame) -> None:
        stop.set()  # draw what has arrived, close the recording, exit 0

    signal.signal(signal.SIGTERM, graceful)
    signal.signal(signal.SIGINT, graceful)
    run_viewer(
        args.run, conf, sinks, args.runs_dir, ident=ident, join_timeout=args.join_timeout,
        exit_at_end=exit_at_end, stop=stop, announce=lambda s: print(s, flush=True),
    )  # fmt: skip
    return 0


def _client(args: argparse.Namespace):
    from approximator.client import ApproximatorClient
    from bus.keys import Keys
    from bus.session import config_from_args, open_session

    check_run_name(args.run)
    session = open_session(config_from_args(args))
    return session, ApproximatorClient(session, Keys(args.run))


def cmd_fit(args: argparse.Namespace) -> int:
    import json

    from approximator.client import ServiceError

    methods = ["kernel", "mlp"] if args.method == "all" else [args.method]
    try:
        options = json.loads(args.options) if args.options else {}
    except ValueError as exc:
        raise ValueError(f"--options is not JSON: {exc}") from None
    session, client = _client(args)
    with session:
        try:
            res = client.fit(methods, options, timeout=args.timeout)
        except ServiceError as exc:
            print(f"wolfpack fit: refused ({exc.reason}): {exc}", file=sys.stderr)
            return 1
    snaps = ", ".join(f"agent {a}: episode {e}" for a, e in sorted(res.snapshots.items()))
    print(f"fitted on snapshots of {snaps}")
    for m in res.models:
        print(
            f"  {m['method']:6s} version {m['version']:3d}  {m['samples']:,} samples  "
            f"training accuracy {m['accuracy']:.3f}  {m['seconds']:.2f} s"
        )
    return 0


def cmd_query(args: argparse.Namespace) -> int:
    from approximator.client import ServiceError
    from world.grid_types import ACTION_NAMES

    try:
        states = [[int(x) for x in s.split(",")] for s in args.state]
    except ValueError:
        raise ValueError("--state takes comma-separated integers, e.g. 3,1,0,6,1,0") from None
    session, client = _client(args)
    with session:
        try:
            res = client.act(states, args.method, timeout=args.timeout)
        except ServiceError as exc:
            print(f"wolfpack query: refused ({exc.reason}): {exc}", file=sys.stderr)
            return 1
    print(f"{res.method} model version {res.version}")
    for state, acts, dist in zip(states, res.actions, res.distance, strict=True):
        named = "  ".join(
            f"agent {a}: {ACTION_NAMES[x] if x < len(ACTION_NAMES) else x}"
            for a, x in zip(res.agents, acts, strict=True)
        )
        print(f"  {','.join(map(str, state))}  ->  {named}  (nearest training state {dist:.2f})")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from deploy.evaluation import run_evaluation
    from storage.rundir import RunDir

    check_run_name(args.run)
    run_dir = RunDir(args.runs_dir / args.run)
    spec = load_spec(run_dir.path / "spec.toml")
    methods = ["qtable", "kernel", "mlp"] if args.method == "all" else [args.method]
    if args.starts is None:
        args.starts = "tests" if spec.world.kind == "arena" else "bottom-row"
    session = client = None
    if args.bus:
        session, client = _client(args)
    try:
        report = run_evaluation(
            spec, run_dir, methods=methods, starts=args.starts, count=args.count,
            ask=args.ask, client=client, timeout=args.timeout,
            png=args.png, escape=args.escape,
        )  # fmt: skip
    finally:
        if session is not None:
            session.close()
    print(report["table"])
    if "png" in report:
        print(f"  paths drawn in {report['png']}")
    if (run_dir.path / "report.json").is_file():
        from deploy.local import write_run_report

        write_run_report(run_dir, spec.world.build(spec.world_seed()))
        print(f"  report                   {run_dir.path / 'report.md'}")
    return 0


def cmd_layout(args: argparse.Namespace) -> int:
    from world.grid import GridTransport, builtin_layouts, load_layout, optimal_steps

    if args.arena:
        return _show_arena(args)
    if args.name is None:
        print("\n".join(builtin_layouts()))
        return 0
    layout = load_layout(args.name)
    env = GridTransport(layout, args.agents)
    env.reset()
    print(env.render_ansi(), end="")
    opt = optimal_steps(layout, args.agents)
    print(f"exact optimum from the start with {args.agents} agents: {opt} steps")
    return 0


def _show_arena(args: argparse.Namespace) -> int:
    from world.arena import Arena, builtin_arenas, load_arena

    if args.name is None:
        print("\n".join(builtin_arenas()))
        return 0
    layout = load_arena(args.name)
    env = Arena(layout, args.agents)
    tests = env.evaluation_starts().get("tests")
    env.reset(tests[0] if tests else None, episode=0)
    print(env.render_ansi(), end="")
    x0, x1, y0, y1 = layout.goal
    starts = ", ".join(layout.starts) or "random"
    print(f"room {layout.width:g} x {layout.height:g} mm; goal x {x0:g}-{x1:g}, y {y0:g}-{y1:g}; "
          f"{len(layout.obstacles)} obstacles; starts: {starts}")  # fmt: skip
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wolfpack",
        description="Distributed multi-robot learning over Zenoh: WoLF-PHC robots learn to "
        "carry a target home together (Luviano Cruz and Yu).",
    )
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "train",
        help="train a spec (in this process with --local)",
        description="Train a run spec. With --local everything runs in this "
        "process; without it this is `wolfpack up`.",
    )
    _add_spec_args(p, dated=True)
    p.add_argument("--local", action="store_true", help="train in this process, no Zenoh")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--listen", action="append", help="without --local: the router's endpoint (see `up`)"
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "up",
        help="run a spec distributed over Zenoh on this machine",
        description="Start a Zenoh router, the world and one process per agent on this "
        "machine, stream their logs, show progress, and stop everything at the end. "
        "Snapshots are byte-identical to `wolfpack train --local` with the same spec and seed.",
    )
    _add_spec_args(p, dated=True)
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="the router's listen endpoint (default tcp/127.0.0.1:7447)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--mode",
        choices=["peer", "client"],
        default="peer",
        help="Zenoh mode of world, agents and approximator: peer (default; they link "
        "directly) or client (everything through the router, like robots that only reach it)",
    )
    p.add_argument(
        "--secure",
        action="store_true",
        help="mutual TLS and access control: a certificate per process (made in "
        "runs/<NAME>/certs unless --certs is given), everything through the router",
    )
    p.add_argument(
        "--certs",
        type=Path,
        metavar="DIR",
        help="with --secure: the directory `wolfpack certs` made for this run",
    )
    p.add_argument(
        "--resume",
        type=Path,
        metavar="RUN_DIR",
        help="continue the run in RUN_DIR (e.g. runs/NAME) from the newest checkpoint that "
        "every process has, with its own spec",
    )
    p.add_argument(
        "--viewer",
        action="store_true",
        help="also record the run with `wolfpack viewer` into runs/<NAME>/run.rrd "
        "(open it with `rerun runs/<NAME>/run.rrd`)",
    )
    p.add_argument(
        "--child-log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level of the child processes",
    )
    p.add_argument(
        "--no-approximator", action="store_true", help="do not start the approximator service"
    )
    p.add_argument(
        "--evaluate",
        metavar="STARTS",
        help="after training: fit kernel and MLP on the service and evaluate every method "
        "from this start set (e.g. bottom-row): the world drives the agent processes, which "
        "ask approximator/act for the states their tables never visited (the whole paper "
        "pipeline)",
    )
    p.set_defaults(func=cmd_up)

    from bus.session import add_session_args

    p = sub.add_parser(
        "router",
        help="run a Zenoh router (one per site)",
        description="A Zenoh router in this process (zenoh-python in router mode). World, "
        "agents and viewers connect to it. Stops on Ctrl-C or SIGTERM.",
    )
    p.add_argument("--run", metavar="NAME", help="also announce alive/router/0 for this run")
    p.add_argument(
        "--runs-dir",
        type=Path,
        help="with --run: write router-0.stats.json into RUNS_DIR/NAME/ on exit",
    )
    add_session_args(p, default_mode="router")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser(
        "world",
        help="run the world simulator of a run",
        description="Serve the world of a spec: wait until every agent is alive, run the "
        "lockstep ticks, end after the spec's episodes. Writes episodes.jsonl and "
        "world-0.stats.json into runs/<NAME>/.",
    )
    _add_spec_args(p, dated=False)
    add_session_args(p)
    _seconds(p, "--join-timeout", 120, "to wait for every agent to join")
    _seconds(p, "--agent-timeout", 30, "an agent may be gone mid-run before the run fails")
    _seconds(p, "--resend-after", 0.25, "before an unanswered observation is sent again")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in RUNS_DIR/NAME from its newest consistent checkpoint "
        "(every agent is rolled back to it), or from the start if it has none",
    )
    p.add_argument(
        "--history-episodes",
        type=int,
        default=50_000,
        metavar="N",
        help="episode summaries world/history keeps for late viewers (default 50000, "
        "about 8 MiB; older ones are forgotten)",
    )
    p.add_argument(
        "--evaluate",
        metavar="STARTS",
        help="after training: fit kernel and MLP on the approximator service, then evaluate "
        "every method from this start set (e.g. bottom-row) with the agent processes, which "
        "stay for it; writes eval-<STARTS>.json",
    )
    p.set_defaults(func=cmd_world)

    p = sub.add_parser(
        "agent",
        help="run one robot of a run",
        description="One robot: joins the run through world/info, learns with WoLF-PHC, "
        "writes its snapshots to runs/<NAME>/agent-<ID>/. Without --spec it takes the "
        "world's spec (then --run is required).",
    )
    p.add_argument("--id", type=int, required=True, help="agent id, 0..agents-1")
    _add_spec_args(p, dated=False, spec_default=None)
    add_session_args(p)
    _seconds(p, "--join-timeout", 120, "to wait for the world to answer")
    _seconds(p, "--world-timeout", 30, "the world may be gone mid-run before giving up")
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser(
        "certs",
        help="make a CA, certificates and Zenoh configs for a secure run",
        description="Make a private CA and one certificate per identity of run NAME "
        "(router, world, agent-<id>, approximator, viewer), and for each a Zenoh config: "
        "the router listens with mutual TLS and allows each identity only its own keys; "
        "everyone else connects to it as a client. Each .json5 holds its private key.",
    )
    p.add_argument("--run", required=True, metavar="NAME", help="the run the certificates are for")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory")
    p.add_argument("--agents", type=int, default=2, help="number of agents (default 2)")
    p.add_argument(
        "--host",
        action="append",
        metavar="NAME_OR_IP",
        help="a name or address clients use to reach the router (repeatable; "
        "default localhost and 127.0.0.1); the first goes into the clients' endpoint",
    )
    p.add_argument(
        "--endpoint",
        metavar="tls/HOST:PORT",
        help="the router's endpoint in the configs (default tls/<first host>:7447)",
    )
    p.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    p.set_defaults(func=cmd_certs)

    p = sub.add_parser(
        "approximator",
        help="run the approximator service of a run",
        description="Kernel smoothing and MLP models fitted on demand from the agents' "
        "Q-table snapshots (queryable approximator/fit), answering actions for any state "
        "(queryable approximator/act). Caches snapshots as agents publish them, so it can fit "
        "after they left; models, cached snapshots and stats live in "
        "runs/<NAME>/approximator/ and are reloaded on restart. Stops on Ctrl-C or SIGTERM.",
    )
    p.add_argument("--run", metavar="NAME", required=True, help="the run to serve")
    p.add_argument("--runs-dir", default="runs", type=Path, help="run directories (default ./runs)")
    add_session_args(p)
    p.set_defaults(func=cmd_approximator)

    p = sub.add_parser(
        "viewer",
        help="watch a run in Rerun, live, from any host, at any time",
        description="Attach to run NAME on the bus (any time: the history so far comes "
        "from world/history) and stream it to Rerun: the map, agents, target and paths each "
        "tick; returns, steps and deliveries per episode; visited states and a Q-value map per "
        "agent at each snapshot; approximator answers with their latency. Sinks (several at "
        "once): --save FILE.rrd, --serve-web (Rerun's web viewer served from here; the default "
        "when no sink is given), --connect-viewer URL. It never slows or changes the run: it "
        "subscribes only to what is published with congestion control DROP and connects as a "
        "Zenoh client with a short lease. SIGTERM or Ctrl-C: close the recording and exit 0.",
    )
    p.add_argument("--run", metavar="NAME", required=True, help="the run to watch")
    p.add_argument("--save", type=Path, metavar="FILE.rrd", help="write the recording to a file")
    p.add_argument(
        "--serve-web", action="store_true", help="serve Rerun's web viewer here (URL printed)"
    )
    p.add_argument("--web-port", type=int, default=9090, help="web viewer port (default 9090)")
    p.add_argument(
        "--grpc-port", type=int, default=9876, help="port of the served gRPC stream (default 9876)"
    )
    p.add_argument(
        "--connect-viewer", action="append", default=[], metavar="URL",
        help="stream to a running Rerun viewer or gRPC server, e.g. "
        "rerun+http://127.0.0.1:9876/proxy (repeatable)",
    )  # fmt: skip
    p.add_argument(
        "--memory-limit", default="1GiB",
        help="with --serve-web: data kept for browsers that connect later (default 1GiB)",
    )  # fmt: skip
    p.add_argument(
        "--exit-at-end", action=argparse.BooleanOptionalAction, default=None,
        help="exit once the run is over (default: yes, unless serving the web viewer)",
    )  # fmt: skip
    p.add_argument("--id", metavar="ID", help="this viewer's id, alive/viewer/<ID> (default pid)")
    p.add_argument(
        "--runs-dir", type=Path,
        help="write viewer-<ID>.stats.json into RUNS_DIR/NAME/ (default: no stats file)",
    )  # fmt: skip
    _seconds(p, "--join-timeout", 120, "to wait for the run's world")
    _seconds(p, "--lease", 1.0, "of silence after which the router drops this viewer (0: Zenoh's)")
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_viewer)

    p = sub.add_parser(
        "fit",
        help="ask the approximator service to fit its models",
        description="Fit kernel and/or MLP models on the run's latest snapshots "
        "(approximator/fit) and print version, samples, training accuracy and seconds.",
    )
    p.add_argument("--run", metavar="NAME", required=True)
    p.add_argument("--method", choices=["kernel", "mlp", "all"], default="all")
    p.add_argument(
        "--options",
        metavar="JSON",
        help='per-method options, e.g. \'{"kernel": {"mode": "vote", "bandwidth": 0.5}}\'',
    )
    _seconds(p, "--timeout", 300, "to wait for the fit")
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser(
        "query",
        help="ask the approximator service for actions",
        description="Actions of every agent for one or more states (approximator/act), "
        "with the model version and the distance to the nearest training state.",
    )
    p.add_argument("--run", metavar="NAME", required=True)
    p.add_argument(
        "--state", action="append", required=True, metavar="X1,Y1,G1,...",
        help="an observation vector, e.g. 3,1,0,6,1,0 (repeatable)",
    )  # fmt: skip
    p.add_argument("--method", choices=["kernel", "mlp"], default="kernel")
    _seconds(p, "--timeout", 5, "to wait for the answer")
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_query)

    p = sub.add_parser(
        "eval",
        help="evaluate a finished run from many starts, with and without the approximator",
        description="The paper's second-phase test: the run's Q-tables act greedily from "
        "every bottom-row start pair (or a seeded set of random free starts); where a table "
        "does not know the state the approximator answers. Prints success rate, mean steps, "
        "mean ratio to the exact optimum and the share of steps the approximator answered, "
        "per method; writes eval-<starts>.json and a PNG of the delivered paths into the run "
        "directory. Models: over the bus with --bus (approximator/act, the spec's timeout), "
        "else the service's saved models, else fitted in this process.",
    )
    p.add_argument("--run", metavar="NAME", required=True)
    p.add_argument("--runs-dir", default="runs", type=Path, help="run directories (default ./runs)")
    p.add_argument(
        "--starts",
        help="start set: the world's own (grid: layout, bottom-row; arena: tests, random) "
        "or, on the grid, random-free (default: bottom-row on the grid, tests in the arena)",
    )
    p.add_argument("--count", type=int, default=100, help="random-free: how many starts")
    p.add_argument("--method", choices=["qtable", "kernel", "mlp", "all"], default="all")
    p.add_argument(
        "--ask", choices=["unvisited", "uninformed"], help="when robots ask (default: the spec's)"
    )
    p.add_argument("--bus", action="store_true", help="ask the approximator service over Zenoh")
    p.add_argument(
        "--escape",
        action="store_true",
        help="loop escape: a robot that sees a joint state again for the k-th time in an "
        "episode shifts its greedy action by k (not the paper's policy; reported as such)",
    )
    p.add_argument("--timeout", type=float, help="with --bus: seconds per query (spec's)")
    p.add_argument("--png", type=Path, help="where to draw the paths (default in the run dir)")
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "layout",
        help="show a grid layout and its exact optimum (or an arena with --arena)",
        description="Print a built-in layout (or a layout TOML file) and the "
        "exact minimum number of steps to deliver from its start. "
        "Without NAME, list the built-in layouts. With --arena: an arena room "
        "(world/arenas), its robots at the first test's start, 100 mm a character.",
    )
    p.add_argument("name", nargs="?", help="built-in layout name or path to a layout TOML")
    p.add_argument("--agents", type=int, default=2, help="number of agents (default 2)")
    p.add_argument("--arena", action="store_true", help="an arena room, not a grid layout")
    p.set_defaults(func=cmd_layout)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    signal.signal(signal.SIGTERM, _terminate)
    try:
        code = args.func(args)
        sys.stdout.flush()  # a reader that went away shows here, not at interpreter exit
        return code
    except BrokenPipeError:
        return _reader_gone()
    except (SpecError, FileNotFoundError, ValueError) as exc:
        print(f"wolfpack: error: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, ConnectionError, TimeoutError) as exc:
        log.error("%s", exc)
        print(f"wolfpack: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("wolfpack: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        return 143


def _reader_gone() -> int:
    """``wolfpack layout paper | head -3``: the reader left; exit quietly, as ``cat`` would
    (128 + SIGPIPE), with stdout pointed at /dev/null so the final flush cannot fail."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 128 + signal.SIGPIPE


class Terminated(BaseException):
    """SIGTERM: unwind (closing Zenoh sessions on the way) and exit 143."""


def _terminate(signum, frame) -> None:
    raise Terminated()


if __name__ == "__main__":
    sys.exit(main())
