"""What the run commands share: the spec flags (``--spec``, ``--seed``, ``--episodes``,
``--run``, ``--runs-dir``), the spec they name, and flags of seconds."""

from __future__ import annotations

import argparse
import time
from importlib import resources
from pathlib import Path

from deploy.spec import RunSpec, SpecError, check_run_name, load_spec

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


def add_spec_args(
    p: argparse.ArgumentParser, *, dated: bool, spec_default: str | None = DEFAULT_SPEC
) -> None:
    if spec_default is None:
        spec_help = "run spec (TOML path or built-in name), checked against the world's "
        spec_help += "(default: take the world's)"
    else:
        spec_help = f"run spec: a TOML path or a built-in name (default {spec_default})"
    p.add_argument("--spec", default=spec_default, help=spec_help)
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


def add_seconds(p: argparse.ArgumentParser, flag: str, default: float, what: str) -> None:
    p.add_argument(flag, type=float, default=float(default), metavar="SECONDS",
                   help=f"seconds {what} (default {default:g})")  # fmt: skip
