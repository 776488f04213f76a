"""``wolfpack viewer``: watch a run in Rerun, live, from any host, at any time."""

from __future__ import annotations

import argparse
import signal
from pathlib import Path

from bus.session import add_session_args
from deploy import lifeline
from deploy.commands.common import add_seconds
from deploy.spec import check_run_name


def add_viewer(sub: argparse._SubParsersAction) -> None:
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
    add_seconds(p, "--join-timeout", 120, "to wait for the run's world")
    add_seconds(
        p, "--lease", 1.0, "of silence after which the router drops this viewer (0: Zenoh's)"
    )
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_viewer)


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
        lifeline.begin_stop()  # its parent gone too: the watch lets this stop finish
        stop.set()  # draw what has arrived, close the recording, exit 0

    signal.signal(signal.SIGTERM, graceful)
    signal.signal(signal.SIGINT, graceful)
    run_viewer(
        args.run, conf, sinks, args.runs_dir, ident=ident, join_timeout=args.join_timeout,
        exit_at_end=exit_at_end, stop=stop, announce=lambda s: print(s, flush=True),
    )  # fmt: skip
    return 0
