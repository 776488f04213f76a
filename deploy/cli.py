"""The ``wolfpack`` command line.

Every command has ``--help``.  ``wolfpack train --local`` trains in one process;
``wolfpack up`` runs the same spec distributed over Zenoh on this machine (router, world and
one process per agent); ``wolfpack router|world|agent`` start one piece each, for runs that
span machines.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from importlib import resources
from pathlib import Path

from deploy.spec import RunSpec, SpecError, check_run_name, load_spec

log = logging.getLogger("wolfpack")

DEFAULT_SPEC = "grid-paper"


def resolve_spec_path(name_or_path: str) -> Path:
    """A spec by path, or a built-in one by name (``grid-paper``)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix != ".toml":
        res = resources.files("deploy") / "specs" / f"{name_or_path}.toml"
        if res.is_file():
            return Path(str(res))
    raise SpecError(
        f"spec not found: {name_or_path} (give a path or a built-in name: "
        f"{', '.join(builtin_specs())})"
    )


def builtin_specs() -> list[str]:
    d = resources.files("deploy") / "specs"
    return sorted(p.name.removesuffix(".toml") for p in d.iterdir() if p.name.endswith(".toml"))


def spec_from_args(args: argparse.Namespace, *, dated: bool) -> RunSpec:
    """Load ``--spec`` and apply ``--seed``, ``--episodes`` and ``--run``.  Without ``--run``
    the run is named after the spec, with the date and time appended if ``dated``."""
    spec = load_spec(resolve_spec_path(args.spec))
    name = args.run
    if name is None:
        name = spec.run.name + (time.strftime("-%Y%m%d-%H%M%S") if dated else "")
    try:
        check_run_name(name)
    except ValueError as exc:
        raise SpecError(str(exc)) from exc
    return spec.with_overrides(seed=args.seed, episodes=args.episodes, name=name)


def _add_spec_args(p: argparse.ArgumentParser, *, dated: bool) -> None:
    p.add_argument(
        "--spec",
        default=DEFAULT_SPEC,
        help=f"run spec: a TOML path or a built-in name (default {DEFAULT_SPEC})",
    )
    p.add_argument("--seed", type=int, help="override the spec's run.seed")
    p.add_argument("--episodes", type=int, help="override the spec's run.episodes")
    p.add_argument(
        "--run",
        metavar="NAME",
        help="run name: the Zenoh prefix wolfpack/<NAME> and the directory "
        "runs/<NAME> (default: the spec's name" + (" plus date and time)" if dated else ")"),
    )
    p.add_argument(
        "--runs-dir", default="runs", type=Path, help="where run directories go (default ./runs)"
    )


# -- commands --------------------------------------------------------------------------------
def cmd_train(args: argparse.Namespace) -> int:
    if not args.local:
        from deploy.launcher import up_from_args

        return up_from_args(args)
    from deploy.local import train_local
    from deploy.report import format_report
    from deploy.rundir import RunDir

    spec = spec_from_args(args, dated=True)
    run_dir = RunDir(args.runs_dir / spec.run.name)
    log.info("training %s in-process -> %s", spec.run.name, run_dir.path)
    result = train_local(spec, run_dir, progress=not args.no_progress)
    print(format_report(result.report))
    print(f"  run directory            {run_dir.path}")
    return 0


def cmd_layout(args: argparse.Namespace) -> int:
    from world.grid import GridTransport, builtin_layouts, load_layout
    from world.solver import optimal_steps

    if args.name is None:
        print("\n".join(builtin_layouts()))
        return 0
    layout = load_layout(args.name)
    env = GridTransport(layout, args.agents)
    env.reset()
    print(env.render_ansi(), end="")
    opt = optimal_steps(layout, args.agents)
    print(f"exact optimum from the start with {args.agents} agents: {opt} steps")
    return 0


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

    p = sub.add_parser(
        "train",
        help="train a spec (in this process with --local)",
        description="Train a run spec. With --local everything runs in this "
        "process; without it this is `wolfpack up`.",
    )
    _add_spec_args(p, dated=True)
    p.add_argument("--local", action="store_true", help="train in this process, no Zenoh")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "layout",
        help="show a grid layout and its exact optimum",
        description="Print a built-in layout (or a layout TOML file) and the "
        "exact minimum number of steps to deliver from its start. "
        "Without NAME, list the built-in layouts.",
    )
    p.add_argument("name", nargs="?", help="built-in layout name or path to a layout TOML")
    p.add_argument("--agents", type=int, default=2, help="number of agents (default 2)")
    p.set_defaults(func=cmd_layout)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    try:
        return args.func(args)
    except (SpecError, FileNotFoundError, ValueError) as exc:
        print(f"wolfpack: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("wolfpack: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
