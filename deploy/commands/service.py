"""``wolfpack fit`` and ``wolfpack query``: ask a run's approximator service over the bus."""

from __future__ import annotations

import argparse
import sys
import time

from bus.session import add_session_args
from deploy.commands.common import add_seconds
from deploy.spec import check_run_name


def add_fit(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fit",
        help="ask the approximator service to fit its models",
        description="Fit kernel and/or MLP models on the run's latest snapshots "
        "(approximator/fit) and print version, samples, training accuracy and seconds.",
    )
    p.add_argument("--run", metavar="NAME", required=True, help="the run whose service fits")
    p.add_argument(
        "--method",
        choices=["kernel", "mlp", "all"],
        default="all",
        help="which model to fit (default all: kernel and mlp)",
    )
    p.add_argument(
        "--options",
        metavar="JSON",
        help='per-method options, e.g. \'{"kernel": {"mode": "vote", "bandwidth": 0.5}}\'',
    )
    add_seconds(p, "--timeout", 300, "to wait for the fit")
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_fit)


def add_query(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "query",
        help="ask the approximator service for actions",
        description="Actions of every agent for one or more states (approximator/act), "
        "with the model version and the distance to the nearest training state.",
    )
    p.add_argument("--run", metavar="NAME", required=True, help="the run whose service answers")
    p.add_argument(
        "--state", action="append", required=True, metavar="X1,Y1,G1,...",
        help="an observation vector, e.g. 3,1,0,6,1,0 or -1,1,0,... (repeatable)",
    )  # fmt: skip
    p.add_argument(
        "--method",
        choices=["kernel", "mlp"],
        default="kernel",
        help="which fitted model answers (default kernel)",
    )
    add_seconds(p, "--timeout", 5, "to wait for the answer")
    add_session_args(p, default_mode="client")
    p.set_defaults(func=cmd_query)


def open_client(args: argparse.Namespace):
    """A session on the run's bus and an approximator client over it (``--run``)."""
    from approximator.client import ApproximatorClient
    from bus.keys import Keys
    from bus.session import config_from_args, open_session

    check_run_name(args.run)
    session = open_session(config_from_args(args))
    return session, ApproximatorClient(session, Keys(args.run))


def failure(exc, client, seconds: float) -> str:
    """What a failed request to the service means: refused with a reason, or no reply
    (because nothing serves the key, when the query ended before its timeout)."""
    if exc.reason != "timeout":
        return f"refused ({exc.reason}): {exc}"
    alive = client.keys.alive("approximator", 0)
    if not any(r.ok is not None for r in client.session.liveliness().get(alive, timeout=1.0)):
        return (
            f"no approximator service serves {client.keys.root} (no {alive}; the query ended "
            f"after {seconds:.1f}s without a reply): start `wolfpack approximator --run "
            f"{client.keys.run}` on the run's bus"
        )
    return f"the service did not answer within {seconds:.1f}s ({exc})"


def cmd_fit(args: argparse.Namespace) -> int:
    import json

    from approximator.client import ServiceError

    methods = ["kernel", "mlp"] if args.method == "all" else [args.method]
    try:
        options = json.loads(args.options) if args.options else {}
    except ValueError as exc:
        raise ValueError(f"--options is not JSON: {exc}") from None
    session, client = open_client(args)
    with session:
        t0 = time.monotonic()
        try:
            res = client.fit(methods, options, timeout=args.timeout)
        except ServiceError as exc:
            print(f"wolfpack fit: {failure(exc, client, time.monotonic() - t0)}", file=sys.stderr)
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
    session, client = open_client(args)
    with session:
        t0 = time.monotonic()
        try:
            res = client.act(states, args.method, timeout=args.timeout)
        except ServiceError as exc:
            print(f"wolfpack query: {failure(exc, client, time.monotonic() - t0)}",
                  file=sys.stderr)  # fmt: skip
            return 1
    print(f"{res.method} model version {res.version}")
    for state, acts, dist in zip(states, res.actions, res.distance, strict=True):
        named = "  ".join(
            f"agent {a}: {ACTION_NAMES[x] if x < len(ACTION_NAMES) else x}"
            for a, x in zip(res.agents, acts, strict=True)
        )
        print(f"  {','.join(map(str, state))}  ->  {named}  (nearest training state {dist:.2f})")
    return 0
