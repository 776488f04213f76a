"""The ``wolfpack`` command line.

Every command has ``--help``.  ``wolfpack train --local`` trains in one process;
``wolfpack up`` runs the same spec distributed over Zenoh on this machine (router, world and
one process per agent); ``wolfpack router|world|agent`` start one piece each, for runs that
span machines.  Each command lives in :mod:`deploy.commands`; this module puts them together
and turns errors into exit codes.

Commands of packages on a floor above ``deploy`` (``wolfpack study``, :mod:`study.command`)
are not imported here: they register themselves as entry points of the group
:data:`PLUGIN_GROUP` (pyproject.toml's ``[project.entry-points."wolfpack.commands"]``), each
a function that adds its subcommand to the parser, listed after the built-in ones.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from importlib.metadata import entry_points

from deploy import lifeline
from deploy.commands import certs, evaluate, layout, nodes, ros2, run, service, viewer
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
    ros2.add_ros2,
)

PLUGIN_GROUP = "wolfpack.commands"
"""The entry-point group of commands that packages above ``deploy`` add (``study``)."""


def plugin_commands() -> list:
    """The ``add(subparsers)`` functions registered under :data:`PLUGIN_GROUP`, by name."""
    return [ep.load() for ep in sorted(entry_points(group=PLUGIN_GROUP), key=lambda e: e.name)]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wolfpack",
        description="Distributed multi-robot learning over Zenoh: WoLF-PHC robots learn to "
        "carry a target home together (Luviano Cruz and Yu).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (*COMMANDS, *plugin_commands()):
        add(sub)
    return parser


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("wolfpack")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "(not installed)"


def main(argv: list[str] | None = None) -> int:
    lifeline.follow_parent()  # a child of `wolfpack up` ends with it
    if threading.current_thread() is threading.main_thread():
        lifeline.install()
    parser = build_parser()
    args = parser.parse_args(values_of(sys.argv[1:] if argv is None else argv))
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
        print(f"wolfpack: error: {exc}", file=sys.stderr)  # once: not logged as well
        return getattr(exc, "exit_code", 1)
    except lifeline.Stranded as exc:
        print(f"wolfpack: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("wolfpack: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        return 143


VALUE_FLAGS = ("--state",)
"""Flags whose value may start with a minus sign (``--state -1,1,0,...``)."""


def values_of(argv: list[str]) -> list[str]:
    """``argv`` with ``--state -1,...`` as ``--state=-1,...``: argparse takes a value that
    starts with ``-`` (and is not one number) for an option."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a in VALUE_FLAGS and i + 1 < len(argv) and argv[i + 1][:2].lstrip("-")[:1].isdigit():
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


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
    if lifeline.begin_stop():  # once: a second SIGTERM must not cut the unwinding short
        raise Terminated()


if __name__ == "__main__":
    sys.exit(main())
