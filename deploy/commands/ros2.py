"""``wolfpack ros2``: the ROS 2 edge (the ``ros2`` extra, docs/ros2.md).

* ``ros2 sim``: the arena's Kheperas as ROS 2 robots (:mod:`world.ros2.sim`);
* ``ros2 drive``: a finished run's team acting greedily from a start set on ROS 2 robots,
  as ``wolfpack eval`` does on the built-in arena (the same evaluator, one start at a time);
* ``ros2 bridge``: a run on the bus republished on ROS 2, live, and optionally written to a
  rosbag2 file (:mod:`viewer.ros2`).

Every robot gets a zero Twist when these exit, however they exit (but SIGKILL: then the
robots' own command watchdog stops them; the sim's after 0.5 s).
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from pathlib import Path

from bus.session import add_session_args
from deploy.spec import check_run_name, load_spec

log = logging.getLogger("wolfpack.ros2")


def add_ros2(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ros2",
        help="the ROS 2 edge: a simulated arena, a trained team on ROS 2 robots, a bridge",
        description="ROS 2 at the edge of a run (needs the ros2 extra; the domain is "
        "ROS_DOMAIN_ID's): `ros2 sim` simulates the arena's robots as ROS 2 robots, `ros2 "
        "drive` runs a finished run's team on ROS 2 robots, `ros2 bridge` republishes a run "
        "on ROS 2 (and into a rosbag2 file). Topics, types, units and frames: docs/ros2.md.",
    )
    ros2 = p.add_subparsers(dest="ros2_command", required=True, metavar="SUBCOMMAND")
    _add_sim(ros2)
    _add_drive(ros2)
    _add_bridge(ros2)


def _add_sim(sub) -> None:
    p = sub.add_parser(
        "sim",
        help="the arena's Kheperas as ROS 2 robots (real time from Table 2's first test)",
        description="A ROS 2 node simulating the arena's robots with the built-in pymunk "
        "arena: per robot /<ns>/cmd_vel in (Twist), /<ns>/odom, /<ns>/sonar_0..4 (Range), "
        "/<ns>/grasp and /<ns>/bumper (Bool) out; /box/pose, /arena/markers; /sim/reset "
        "(PoseArray) places the robots. --clock real (default): physics on the wall clock, "
        "any Twist followed, a robot stops 0.5 s after its last command; --clock sync: "
        "/clock published, physics advanced one action period once every robot has sent a "
        "Twist (the learner's mode). SIGTERM or Ctrl-C ends it.",
    )
    p.add_argument("--clock", choices=["real", "sync"], default="real",
                   help="real: physics on the wall clock (default); sync: /clock published, "
                   "one step once every robot has commanded")  # fmt: skip
    p.add_argument("--layout", default="paper", help="arena layout: name or TOML (default paper)")
    p.add_argument("--agents", type=int, default=2, help="robots (default 2)")
    p.add_argument(
        "--start", default=None,
        help="a named start of the layout (default: its first test for this many robots)",
    )  # fmt: skip
    p.add_argument("--substeps", type=int, default=5, help="physics steps per action (sync)")
    p.add_argument("--namespace", default="robot_{i}", help="robot i's namespace (with {i})")
    p.add_argument(
        "--watchdog", type=float, default=0.5, help="seconds before a silent robot stops"
    )
    p.add_argument(
        "--stats", metavar="FILE.json",
        help="on exit, write steps, resets and the latency from a step's last reading to the "
        "next step's commands (sync) there",
    )  # fmt: skip
    p.set_defaults(func=cmd_sim)


def cmd_sim(args: argparse.Namespace) -> int:
    from world.arena import load_arena
    from world.ros2.contract import Topics
    from world.ros2.sim import run_sim

    layout = load_arena(args.layout)
    start = None
    if args.start is not None:
        if args.start not in layout.starts:
            raise ValueError(f"--start {args.start!r}: the layout has {sorted(layout.starts)}")
        start = layout.starts[args.start]
    if not 1 <= args.agents <= 8:
        raise ValueError(f"--agents must be in 1..8, got {args.agents}")
    return run_sim(
        dict(layout=layout, n_agents=args.agents, clock=args.clock, start=start,
             substeps=args.substeps, topics=Topics(args.namespace), watchdog=args.watchdog),
        stats=args.stats,
    )  # fmt: skip


def _add_drive(sub) -> None:
    p = sub.add_parser(
        "drive",
        help="a finished run's team acting greedily on ROS 2 robots",
        description="What `wolfpack eval` does on the built-in arena, on ROS 2 robots: the "
        "run's final Q-tables act greedily (eq. 26) from every start of a set, one start at "
        "a time; where a table does not know the state the approximator answers (its saved "
        "models, fitted here if none, or over the bus with --bus). Writes "
        "eval-ros2-<starts>.json into the run directory. Every robot gets a zero Twist on "
        "exit, Ctrl-C or an error.",
    )
    p.add_argument(
        "--run",
        metavar="RUN",
        required=True,
        help="the finished run: its directory (e.g. runs/NAME) or its name in --runs-dir",
    )
    p.add_argument("--runs-dir", default="runs", type=Path, help="run directories (default ./runs)")
    p.add_argument("--starts", default="tests", help="start set (default tests: Table 2)")
    p.add_argument(
        "--method",
        choices=["qtable", "kernel", "mlp", "all"],
        default="all",
        help="which methods to drive (default all: the tables alone, kernel, mlp)",
    )
    p.add_argument("--clock", choices=["sync", "real"], default="sync",
                   help="the robots' clock: the synchronous sim's, or real time")  # fmt: skip
    p.add_argument("--namespace", help="robot i's namespace (with {i}; default robot_{i})")
    p.add_argument("--reading-timeout", type=float, help="seconds to wait for readings (5)")
    p.add_argument("--max-steps", type=int,
                   help="steps a start may take before it counts as not delivered (default: "
                   "the spec's; real robots take 0.2 s a step at least)")  # fmt: skip
    p.add_argument("--bus", action="store_true", help="ask the approximator service over Zenoh")
    p.add_argument("--png", type=Path, help="where to draw the paths (default in the run dir)")
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_drive)


def ros2_spec(spec, *, clock: str, namespace: str | None, timeout: float | None,
              max_steps: int | None = None):  # fmt: skip
    """``spec`` with its arena played on ROS 2 robots (``[world] kind = "ros2"``)."""
    w = spec.world
    if w.kind not in ("arena", "ros2"):
        raise ValueError(f"ros2 drive needs an arena run, not a {w.kind!r} one")
    world = replace(w, kind="ros2", sensor_noise=None, bearing_noise=None, clock=clock,
                    namespace=namespace, reading_timeout=timeout,
                    max_steps=max_steps or w.max_steps)  # fmt: skip
    return replace(spec, world=world)


def cmd_drive(args: argparse.Namespace) -> int:
    from deploy.commands.service import open_client
    from deploy.rundirs import resolve_run

    run_dir = resolve_run(args.run, args.runs_dir)  # a directory or a name, as eval's
    spec = load_spec(run_dir.path / "spec.toml")
    args.run = spec.run.name  # the bus's run name, for --bus
    spec = ros2_spec(spec, clock=args.clock, namespace=args.namespace,
                     timeout=args.reading_timeout, max_steps=args.max_steps)  # fmt: skip
    methods = ["qtable", "kernel", "mlp"] if args.method == "all" else [args.method]
    session = client = None
    if args.bus:
        session, client = open_client(args)
    try:
        report = drive(spec, run_dir, methods=methods, starts=args.starts, client=client,
                       png=args.png)  # fmt: skip
    finally:
        if session is not None:
            session.close()
    print(report["table"])
    if "png" in report:
        print(f"  paths drawn in {report['png']}")
    return 0


def drive(spec, run_dir, *, methods, starts: str = "tests", client=None, png=None) -> dict:
    """Play ``starts`` greedily with the run's tables on the ROS 2 robots of ``spec``'s world
    (one lane: one team), as ``deploy.evaluation.run_evaluation`` does in the arena; write
    ``eval-ros2-<starts>.json``.  The robots are stopped however this ends."""
    from deploy.eval_report import loop_results, write_evaluation
    from deploy.evaluation import (
        evaluation_plan,
        method_asks,
        play_lanes,
        robots_from_snapshots,
    )

    env = spec.world.build(spec.world_seed())
    try:
        snaps = {i: run_dir.read_snapshot(i) for i in range(spec.world.agents)}
        plan = evaluation_plan(spec, env, starts, methods, lanes=1)
        asks, _ = method_asks(methods, run_dir, snaps, env, plan, client, log.info)
        robots = robots_from_snapshots(snaps, env, plan.ask)
        loop = play_lanes([env], robots, plan, asks)
        results = loop_results(loop, env, plan.starts)
    finally:
        env.close()
    where = f"ROS 2 robots ({spec.world.clock} clock), robots in this process"
    labelled = replace(plan, starts_name=f"ros2-{starts}")
    return write_evaluation(spec, run_dir, env, labelled, results, where=where,
                            via_bus=client is not None, png=png)  # fmt: skip


def _add_bridge(sub) -> None:
    p = sub.add_parser(
        "bridge",
        help="republish a run on ROS 2 (and write a rosbag2 file)",
        description="Attach to run NAME on the bus, as the viewer does (world/states, DROP: "
        "it never slows the run), and publish every state on ROS 2 with the sim's topics, "
        "types and frames (odometry, sonars, grasps, bumpers, the box, the room's markers), "
        "so that RViz, Foxglove or `ros2 bag record` see the run live; --bag DIR also writes "
        "what it publishes into a rosbag2 directory (rosbags). Exits when the run is over.",
    )
    p.add_argument("--run", metavar="NAME", required=True, help="the run to republish")
    p.add_argument("--bag", type=Path, metavar="DIR", help="also write a rosbag2 directory")
    p.add_argument("--namespace", default="robot_{i}", help="robot i's namespace (with {i})")
    p.add_argument("--join-timeout", type=float, default=120.0, help="seconds to wait for the run")
    p.add_argument("--id", default="ros2", help="this bridge's id, alive/viewer/<ID>")
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_bridge)


def cmd_bridge(args: argparse.Namespace) -> int:
    from viewer.ros2 import run_bridge

    check_run_name(args.run)
    return run_bridge(args)
