"""``wolfpack train`` and ``wolfpack up``: a spec trained in this process (``train
--local``) or distributed over Zenoh on this machine (``up``, and ``train`` without
``--local``: the same command, with the same flags)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from deploy.commands.common import add_spec_args, resumed_spec, spec_from_args
from deploy.spec import SpecError

log = logging.getLogger("wolfpack")

UP_ONLY = ("listen", "mode", "secure", "certs", "resume", "viewer", "ros2", "no_approximator",
           "evaluate")  # fmt: skip
"""The flags of ``train`` that are ``up``'s: not for ``train --local``."""


def add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a spec (in this process with --local)",
        description="Train a run spec. With --local everything runs in this "
        "process; without it this is `wolfpack up` (and takes its flags).",
    )
    add_spec_args(p, dated=True)
    p.add_argument("--local", action="store_true", help="train in this process, no Zenoh")
    add_run_args(p)
    add_up_args(p)
    p.set_defaults(func=cmd_train)


def add_up(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "up",
        help="run a spec distributed over Zenoh on this machine",
        description="Start a Zenoh router, the world and one process per agent on this "
        "machine, stream their logs, show progress, and stop everything at the end (the "
        "children end with up, however it ends). Snapshots are byte-identical to `wolfpack "
        "train --local` with the same spec and seed.",
    )
    add_spec_args(p, dated=True)
    add_run_args(p)
    add_up_args(p)
    p.set_defaults(func=cmd_up)


def add_run_args(p: argparse.ArgumentParser) -> None:
    """What ``train --local`` and ``up`` share beyond the spec."""
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="a run of this name exists: clear its directory and start it again (without "
        "this, or --resume, an existing run name is refused)",
    )


def add_up_args(p: argparse.ArgumentParser) -> None:
    """``up``'s flags (also ``train``'s, which is ``up`` without ``--local``)."""
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="the endpoint of the router up starts (default tcp/127.0.0.1:7447; its port "
        "must be free: up never joins a router it did not start)",
    )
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
        metavar="RUN",
        help="continue a run from the newest checkpoint that every process has, with its own "
        "spec: RUN is its directory (e.g. runs/NAME) or its name in --runs-dir; a finished "
        "run is left as it is (its report is printed)",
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
    p.add_argument(
        "--policy",
        metavar="NAME",
        help="with --evaluate: how the agents choose (greedy, eq. 26, the default; sample; "
        "epsilon-greedy[:EPSILON]), as wolfpack eval --policy; not greedy: "
        "eval-<STARTS>-<NAME>.json",
    )


def cmd_train(args: argparse.Namespace) -> int:
    if not args.local:
        return up_from_args(args)
    from deploy.local import train_local
    from deploy.report import format_report
    from deploy.rundirs import claim_run
    from storage.rundir import RunDir

    given = [f"--{k.replace('_', '-')}" for k in UP_ONLY if getattr(args, k) not in
             (None, False, "peer")]  # fmt: skip
    if given:
        raise SpecError(f"{', '.join(given)}: for `wolfpack up` (train without --local), "
                        "not train --local")  # fmt: skip
    spec = spec_from_args(args, dated=True)
    run_dir = RunDir(args.runs_dir / spec.run.name)
    with claim_run(run_dir, resume=False, overwrite=args.overwrite,
                   command=f"wolfpack train --local --run {spec.run.name}"):  # fmt: skip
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
    from deploy.launcher import ChildFailed, UpOptions, up
    from deploy.report import format_bus, format_report
    from deploy.rundirs import resolve_run

    if args.resume is not None:
        run = resolve_run(args.resume, args.runs_dir)
        spec = resumed_spec(run, args)  # the run's own: flags may not change it
        args.runs_dir = run.path.parent
    else:
        spec = spec_from_args(args, dated=True)
    options = UpOptions.from_args(args, resume=args.resume is not None)
    try:
        report = up(spec, options)
    except ChildFailed as exc:
        print(f"wolfpack up: {exc}", file=sys.stderr)
        return 1
    run_path = options.runs_dir / spec.run.name
    if report.get("unchanged"):
        print(f"{run_path} is complete: nothing to resume; its report, unchanged:")
    print(format_report(report, spec.world.build(spec.world_seed())))
    bus = report.get("bus")
    if bus:
        print(format_bus(bus))
    ev = report.get("evaluation")
    if ev is not None:
        print(ev["table"])
        if "png" in ev:
            print(f"  paths drawn in {ev['png']}")
    print(f"  run directory            {run_path}")
    if (run_path / "report.md").is_file():
        print(f"  report                   {run_path / 'report.md'}")
    failed = evaluation_failure(ev) if ev is not None else None
    if failed:
        print(f"wolfpack up: the evaluation failed: {failed}", file=sys.stderr)
        return 1
    return 0
