"""``wolfpack train`` and ``wolfpack up``: a spec trained in this process (``train
--local``) or distributed over Zenoh on this machine (``up``, and ``train`` without
``--local``)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from deploy.commands.common import add_spec_args, spec_from_args
from deploy.spec import load_spec

log = logging.getLogger("wolfpack")


def add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a spec (in this process with --local)",
        description="Train a run spec. With --local everything runs in this "
        "process; without it this is `wolfpack up`.",
    )
    add_spec_args(p, dated=True)
    p.add_argument("--local", action="store_true", help="train in this process, no Zenoh")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--listen", action="append", help="without --local: the router's endpoint (see `up`)"
    )
    p.set_defaults(func=cmd_train)


def add_up(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "up",
        help="run a spec distributed over Zenoh on this machine",
        description="Start a Zenoh router, the world and one process per agent on this "
        "machine, stream their logs, show progress, and stop everything at the end. "
        "Snapshots are byte-identical to `wolfpack train --local` with the same spec and seed.",
    )
    add_spec_args(p, dated=True)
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
        "runs/<NAME>/certs unless --certs is given); with --mode peer (default) each process "
        "listens on its own TLS port and enforces the rules of the processes it links to, "
        "with --mode client everything goes through the router",
    )
    p.add_argument(
        "--certs",
        type=Path,
        metavar="DIR",
        help="with --secure: the directory `wolfpack certs` made for this run (its configs "
        "give each process's mode: clients, or peers with --peer)",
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
        "--ros2",
        nargs="?",
        const="live",
        choices=["live", "bag"],
        help="also republish the run on ROS 2 (`wolfpack ros2 bridge`: the arena's poses, "
        "readings, grasps and markers, for RViz, Foxglove, ros2 bag record); `--ros2 bag` "
        "also writes them to runs/<NAME>/ros2-bag (rosbag2). Needs the ros2 extra",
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
    from deploy.eval_report import evaluation_failure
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
            ros2=getattr(args, "ros2", None),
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
