"""``wolfpack eval``: the second-phase test of a finished run, with and without the
approximator."""

from __future__ import annotations

import argparse
from pathlib import Path

from bus.session import add_session_args
from deploy.commands.service import open_client
from deploy.spec import check_run_name, load_spec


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
    p.add_argument("--run", metavar="NAME", required=True)
    p.add_argument("--runs-dir", default="runs", type=Path, help="run directories (default ./runs)")
    p.add_argument(
        "--starts",
        help="start set: the world's own (grid: layout, bottom-row; arena: tests, perturbed, "
        "random and their -noisy variants, played with sensor noise) or, on the grid, "
        "random-free (default: bottom-row on the grid, tests in the arena)",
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
    p.add_argument(
        "--policy",
        default="greedy",
        metavar="NAME",
        help="evaluation policy: greedy (eq. 26, the default), sample (a sample of the learned "
        "pi, eq. 10 with epsilon 0, drawn from a generator seeded by the run seed and the "
        "start) or epsilon-greedy[:EPSILON] (default epsilon 0.05); results go to "
        "eval-<starts>-<policy>.json",
    )
    p.add_argument("--timeout", type=float, help="with --bus: seconds per query (spec's)")
    p.add_argument("--png", type=Path, help="where to draw the paths (default in the run dir)")
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
    from agents.choice import parse_choice
    from deploy.evaluation import run_evaluation
    from storage.rundir import RunDir

    check_run_name(args.run)
    parse_choice(args.policy)  # a bad name is an error before anything is read
    run_dir = RunDir(args.runs_dir / args.run)
    spec = load_spec(run_dir.path / "spec.toml")
    methods = ["qtable", "kernel", "mlp"] if args.method == "all" else [args.method]
    if args.starts is None:
        args.starts = "tests" if spec.world.kind == "arena" else "bottom-row"
    session = client = None
    if args.bus:
        session, client = open_client(args)
    try:
        report = run_evaluation(
            spec, run_dir, methods=methods, starts=args.starts, count=args.count,
            ask=args.ask, client=client, timeout=args.timeout,
            png=args.png, escape=args.escape, policy=args.policy,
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
