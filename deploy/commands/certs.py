"""``wolfpack certs``: a CA, certificates and Zenoh configs for a secure run."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from deploy.commands.common import at_least
from deploy.spec import check_run_name


def add_certs(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "certs",
        help="make a CA, certificates and Zenoh configs for a secure run",
        description="Make a private CA and one certificate per identity of run NAME "
        "(router, world, agent-<id>, approximator, viewer), and for each a Zenoh config: "
        "the router listens with mutual TLS and allows each identity only its own keys; "
        "everyone else connects to it as a client, or with --peer as a peer that also "
        "listens with mutual TLS on its own endpoint, links directly to the others and "
        "enforces the same rules on its own links. Each .json5 holds its private key.",
    )
    p.add_argument("--run", required=True, metavar="NAME", help="the run the certificates are for")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory")
    p.add_argument("--agents", type=at_least(1), default=2, help="number of agents (default 2)")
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
    p.add_argument("--days", type=at_least(1), default=365, help="validity in days (default 365)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="DIR holds a CA already: replace it and every key (refused without this)",
    )
    p.add_argument(
        "--peer",
        action="store_true",
        help="peer configs: each process listens on its own TLS endpoint and links directly "
        "to the others, each enforcing the access rules on its own links",
    )
    p.add_argument(
        "--peer-endpoint",
        action="append",
        default=[],
        metavar="IDENTITY=tls/HOST:PORT",
        help="with --peer: where IDENTITY listens and the others dial it (its certificate "
        "names HOST; repeatable); default tls/<first host>:<7448 + the identity's index>",
    )
    p.set_defaults(func=cmd_certs)


def cmd_certs(args: argparse.Namespace) -> int:
    from deploy.certs import make_certs

    check_run_name(args.run)
    agents = range(args.agents)
    hosts = args.host or ["localhost", "127.0.0.1"]
    peers = None
    if args.peer or args.peer_endpoint:
        peers = {}
        for item in args.peer_endpoint:
            ident, sep, endpoint = item.partition("=")
            if not sep:
                raise ValueError(f"--peer-endpoint {item!r}: expected IDENTITY=tls/HOST:PORT")
            peers[ident] = endpoint
    paths = make_certs(
        args.run, args.out, agents=agents, hosts=hosts, router_endpoint=args.endpoint,
        days=args.days, peers=peers, overwrite=args.overwrite,
    )  # fmt: skip
    print(f"CA and {len(paths)} identities of run {args.run} in {args.out} "
          f"({'peers' if peers is not None else 'clients of the router'}):")  # fmt: skip
    listens = json.loads((args.out / "certs.json").read_text())["peer_endpoints"] or {}
    for ident, p in paths.items():
        where = f"  listens on {listens[ident]}" if ident in listens else ""
        print(f"  {ident:<14} {p}{where}")
    print(f"keep {args.out / 'ca.key'} off the robots; copy each host only its own .json5")
    return 0
