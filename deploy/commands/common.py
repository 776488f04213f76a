"""What the run commands share: the spec flags (``--spec``, ``--seed``, ``--episodes``,
``--run``, ``--runs-dir``), the spec they name, and flags of seconds."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from deploy.spec import (
    RunSpec,
    SpecError,
    builtin_specs,
    check_run_name,
    load_spec,
    resolve_spec_path,
)
from storage.rundir import RunDir

__all__ = ["DEFAULT_SPEC", "builtin_specs", "resolve_spec_path", "spec_from_args"]

DEFAULT_SPEC = "grid-paper"


def spec_from_args(args: argparse.Namespace, *, dated: bool) -> RunSpec:
    """Load ``--spec`` (default grid-paper) and apply ``--seed``, ``--episodes`` and
    ``--run``.  Without ``--run`` the run is named after the spec, with the date and time
    appended if ``dated``."""
    spec = load_spec(resolve_spec_path(args.spec or DEFAULT_SPEC))
    name = args.run
    if name is None:
        name = spec.run.name + (time.strftime("-%Y%m%d-%H%M%S") if dated else "")
    try:
        check_run_name(name)
    except ValueError as exc:
        raise SpecError(str(exc)) from exc
    return spec.with_overrides(seed=args.seed, episodes=args.episodes, name=name)


def resumed_spec(run: RunDir, args: argparse.Namespace) -> RunSpec:
    """The spec of the run being resumed, as it was written when the run was created.
    ``--spec``, ``--seed``, ``--episodes`` and ``--run`` may be given only if they say the
    same: a resume never changes what a run is (SpecError naming what would change)."""
    path = run.path / "spec.toml"
    stored = load_spec(path)
    if stored.run.name != run.name:
        raise SpecError(f"{path}: run.name = {stored.run.name!r}, but the run directory is "
                        f"{run.name!r}")  # fmt: skip
    base = stored if args.spec is None else load_spec(resolve_spec_path(args.spec))
    try:
        asked = base.with_overrides(seed=args.seed, episodes=args.episodes,
                                    name=args.run or stored.run.name)  # fmt: skip
    except SpecError as exc:
        raise SpecError(f"with --resume: {exc}") from None
    if asked.digest() != stored.digest():
        changes = _differences(stored.to_dict(), asked.to_dict())
        raise SpecError(
            f"{path}: a resume continues the run as it was specified; {'; '.join(changes)} "
            "would change it (start another run with --run NAME, or this one again with "
            "--overwrite)"
        )
    return stored


def _differences(old: dict, new: dict) -> list[str]:
    out = []
    for table in sorted(set(old) | set(new)):
        a, b = old.get(table, {}), new.get(table, {})
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                out.append(f"{table}.{key} {a.get(key)!r} -> {b.get(key)!r}")
    return out


def add_spec_args(
    p: argparse.ArgumentParser, *, dated: bool, spec_default: str | None = DEFAULT_SPEC
) -> None:
    if spec_default is None:
        spec_help = "run spec (TOML path or built-in name), checked against the world's "
        spec_help += "(default: take the world's)"
    else:
        spec_help = f"run spec: a TOML path or a built-in name (default {spec_default}; "
        spec_help += "with --resume, the run's own)"
    p.add_argument("--spec", help=spec_help)
    p.add_argument("--seed", type=at_least(0), help="override the spec's run.seed")
    p.add_argument("--episodes", type=at_least(1), help="override the spec's run.episodes")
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


def at_least(low: int):
    """An argparse type: an integer >= ``low``, else a usage error saying so (exit 2)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse
