"""The ``wolfpack`` command line.

Every command has ``--help``.  ``wolfpack train --local`` trains in one process;
``wolfpack up`` runs the same spec distributed over Zenoh on this machine (router, world and
one process per agent); ``wolfpack router|world|agent`` start one piece each, for runs that
span machines.  Each command lives in :mod:`deploy.commands`; this module puts them together
and turns errors into exit codes.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys

from deploy.commands import certs, evaluate, layout, nodes, ros2, run, service, study, viewer
from deploy.spec import SpecError

log = logging.getLogger("wolfpack")

# in the order ``wolfpack --help`` lists them
COMMANDS = (
    run.add_train,
    run.add_up,
    nodes.add_router,
    nodes.add_world,
    nodes.add_agent,
    certs.add_certs,
    nodes.add_approximator,
    viewer.add_viewer,
    service.add_fit,
    service.add_query,
    evaluate.add_eval,
    layout.add_layout,
    study.add_study,
    ros2.add_ros2,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wolfpack",
        description="Distributed multi-robot learning over Zenoh: WoLF-PHC robots learn to "
        "carry a target home together (Luviano Cruz and Yu).",
    )
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    signal.signal(signal.SIGTERM, _terminate)
    try:
        code = args.func(args)
        sys.stdout.flush()  # a reader that went away shows here, not at interpreter exit
        return code
    except BrokenPipeError:
        return _reader_gone()
    except (SpecError, FileNotFoundError, ValueError) as exc:
        print(f"wolfpack: error: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, ConnectionError, TimeoutError) as exc:
        log.error("%s", exc)
        print(f"wolfpack: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("wolfpack: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        return 143


def _reader_gone() -> int:
    """``wolfpack layout paper | head -3``: the reader left; exit quietly, as ``cat`` would
    (128 + SIGPIPE), with stdout pointed at /dev/null so the final flush cannot fail."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 128 + signal.SIGPIPE


class Terminated(BaseException):
    """SIGTERM: unwind (closing Zenoh sessions on the way) and exit 143."""


def _terminate(signum, frame) -> None:
    raise Terminated()


if __name__ == "__main__":
    sys.exit(main())
