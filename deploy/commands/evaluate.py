"""``wolfpack eval``: the second-phase test of a finished run, with and without the
approximator."""

from __future__ import annotations

import argparse
from pathlib import Path

from bus.session import add_session_args
from deploy.commands.common import at_least
from deploy.commands.service import open_client
from deploy.eval_report import evaluation_failure
from deploy.spec import load_spec


def add_eval(sub: argparse._SubParsersAction) -> None:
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
    p.add_argument(
        "--run",
        metavar="RUN",
        required=True,
        help="the run: its directory (e.g. runs/NAME) or its name in --runs-dir",
    )
    p.add_argument("--runs-dir", default="runs", type=Path, help="run directories (default ./runs)")
    p.add_argument(
        "--starts",
        help="start set: the world's own (grid: layout, bottom-row; arena: tests, perturbed, "
        "random and their -noisy variants, played with sensor noise) or, on the grid, "
        "random-free (default: bottom-row on the grid, tests in the arena)",
    )
    p.add_argument(
        "--count", type=at_least(1), default=100, help="random-free: how many starts (default 100)"
    )
    p.add_argument(
        "--method",
        choices=["qtable", "kernel", "mlp", "all"],
        default="all",
        help="which methods to evaluate (default all: the tables alone, kernel, mlp)",
    )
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
    p.add_argument(
        "--policy",
        default="greedy",
        metavar="NAME",
        help="evaluation policy: greedy (eq. 26, the default), sample (a sample of the learned "
        "pi, eq. 10 with epsilon 0, drawn from a generator seeded by the run seed and the "
        "start) or epsilon-greedy[:EPSILON] (default epsilon 0.05); results go to "
        "eval-<starts>-<policy>.json",
    )
    p.add_argument(
        "--timeout", type=float, metavar="SECONDS",
        help="with --bus: seconds a robot waits for each answer (default: the spec's)",
    )  # fmt: skip
    p.add_argument("--png", type=Path, help="where to draw the paths (default in the run dir)")
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
    from agents.choice import parse_choice
    from deploy.rundirs import resolve_run

    parse_choice(args.policy)  # a bad name is an error before anything is read
    run_dir = resolve_run(args.run, args.runs_dir)
    spec = load_spec(run_dir.path / "spec.toml")
    args.run = spec.run.name  # the bus's run name, for --bus
    methods = ["qtable", "kernel", "mlp"] if args.method == "all" else [args.method]
    if args.starts is None:
        args.starts = "tests" if spec.world.kind == "arena" else "bottom-row"
    session = client = None
    if args.bus:
        session, client = open_client(args)
        _check_service(session, client, args)
    try:
        from deploy.evaluation import run_evaluation  # after the bus: its errors come first

        report = run_evaluation(
            spec, run_dir, methods=methods, starts=args.starts, count=args.count,
            ask=args.ask, client=client, timeout=args.timeout,
            png=args.png, escape=args.escape, policy=args.policy,
        )  # fmt: skip
    finally:
        if session is not None:
            session.close()
    failed = evaluation_failure(report)
    if failed:
        report["table"] = f"EVALUATION FAILED: {failed}\n{report['table']}"
    print(report["table"])
    if "png" in report:
        print(f"  paths drawn in {report['png']}")
    if (run_dir.path / "report.json").is_file():
        from deploy.local import write_run_report

        write_run_report(run_dir, spec.world.build(spec.world_seed()))
        print(f"  report                   {run_dir.path / 'report.md'}")
    return 1 if failed else 0


SERVICE_WAIT = 5.0
"""Seconds ``eval --bus`` waits for the run's approximator service to be there."""


def _check_service(session, client, args) -> None:
    """``eval --bus`` needs the service: without it every answer would be the tables' own."""
    from bus.session import wait_alive

    alive = client.keys.alive("approximator", 0)
    if not wait_alive(session, alive, timeout=SERVICE_WAIT):
        session.close()
        raise ConnectionError(
            f"no approximator service serves {client.keys.root} (no {alive} within "
            f"{SERVICE_WAIT:g}s): start `wolfpack approximator --run {args.run}` on the run's "
            "bus, or evaluate without --bus"
        )
