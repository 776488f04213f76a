"""``wolfpack certs``: a CA, certificates and Zenoh configs for a secure run."""

from __future__ import annotations

import argparse
from pathlib import Path

from deploy.spec import check_run_name


def add_certs(sub: argparse._SubParsersAction) -> None:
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
