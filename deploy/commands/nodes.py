"""``wolfpack router|world|agent|approximator``: one process of a run each, for runs that
span machines (``wolfpack up`` starts the same commands as its children)."""

from __future__ import annotations

import argparse
from pathlib import Path

from bus.session import add_session_args
from deploy.commands.common import (
    add_seconds,
    add_spec_args,
    at_least,
    resumed_spec,
    spec_from_args,
)
from deploy.spec import SpecError, check_run_name
from storage.rundir import RunDir


def add_router(sub: argparse._SubParsersAction) -> None:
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


def add_world(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "world",
        help="run the world simulator of a run",
        description="Serve the world of a spec: wait until every agent is alive, run the "
        "lockstep ticks, end after the spec's episodes. Writes episodes.jsonl and "
        "world-0.stats.json into runs/<NAME>/.",
    )
    add_spec_args(p, dated=False)
    add_session_args(p)
    from world.server import Timeouts  # the world's defaults, in one place

    add_seconds(p, "--join-timeout", Timeouts.join, "to wait for every agent to join")
    add_seconds(p, "--agent-timeout", Timeouts.agent, "an agent may be gone mid-run before the "
                "run fails")  # fmt: skip
    add_seconds(p, "--resend-after", Timeouts.resend_after, "before an unanswered observation "
                "is sent again")  # fmt: skip
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in RUNS_DIR/NAME from its newest consistent checkpoint "
        "(every agent is rolled back to it), or from the start if it has none; the spec is "
        "the run's own (spec.toml)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="a run of this name exists: clear its directory and start it again (without "
        "this, or --resume, an existing run name is refused)",
    )
    p.add_argument(
        "--history-episodes",
        type=at_least(1),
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
        "stay for it; writes eval-<STARTS>.json; exits 3 if the evaluation could not be "
        "played (no approximator service, no models, an agent lost)",
    )
    p.add_argument(
        "--policy",
        default="greedy",
        metavar="NAME",
        help="with --evaluate: how the agents choose (greedy, eq. 26, the default; sample; "
        "epsilon-greedy[:EPSILON]), as wolfpack eval --policy; not greedy: "
        "eval-<STARTS>-<NAME>.json",
    )
    from deploy.nodes import APPROXIMATOR_WAIT

    add_seconds(p, "--approximator-timeout", APPROXIMATOR_WAIT,
                "to wait for the approximator service before the evaluation's fits")  # fmt: skip
    p.set_defaults(func=cmd_world)


def add_agent(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "agent",
        help="run one robot of a run",
        description="One robot: joins the run through world/info, learns with WoLF-PHC, "
        "writes its snapshots to runs/<NAME>/agent-<ID>/. Without --spec it takes the "
        "world's spec (then --run is required).",
    )
    p.add_argument("--id", type=at_least(0), required=True, help="agent id, 0..agents-1")
    add_spec_args(p, dated=False, spec_default=None)
    add_session_args(p)
    add_seconds(p, "--join-timeout", 120, "to wait for the world to answer")
    add_seconds(p, "--world-timeout", 30, "the world may be gone mid-run before giving up")
    p.set_defaults(func=cmd_agent)


def add_approximator(sub: argparse._SubParsersAction) -> None:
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
    p.add_argument(
        "--answer-cache",
        type=at_least(0),
        default=None,
        metavar="STATES",
        help="states whose answers are kept per method and model version (default 32768; "
        "0: compute every query)",
    )
    add_session_args(p)
    p.set_defaults(func=cmd_approximator)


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
    from world.server import Timeouts

    if args.resume:
        name = args.run or (spec_from_args(args, dated=False).run.name if args.spec else None)
        if name is None:
            raise SpecError("with --resume, give --run NAME (the run in --runs-dir to continue)")
        spec = resumed_spec(RunDir(args.runs_dir / name), args)
    else:
        spec = spec_from_args(args, dated=False)
    run_world(
        spec,
        config_from_args(args),
        args.runs_dir,
        timeouts=Timeouts(args.resend_after, args.join_timeout, args.agent_timeout),
        resume=args.resume,
        overwrite=args.overwrite,
        history_limit=args.history_episodes,
        evaluate=args.evaluate,
        policy=args.policy,
        approximator_wait=args.approximator_timeout,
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


def cmd_approximator(args: argparse.Namespace) -> int:
    from bus.session import config_from_args
    from deploy.nodes import run_approximator

    check_run_name(args.run)
    run_approximator(
        args.run, config_from_args(args), args.runs_dir, cache_states=args.answer_cache
    )
    return 0
