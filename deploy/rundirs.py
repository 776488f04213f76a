"""Which run directory a command means, and taking it for writing.

A run is named by its directory: ``up --resume`` and ``eval --run`` take a path to it
(``runs/NAME``, anything with a ``/``, or an existing run directory) or a name looked up in
``--runs-dir``.  A writer takes its run with :func:`claim_run`: the directory's lock
(:mod:`storage.lock`: one writer at a time), and a run name already used is refused unless
the writer resumes it or was told to overwrite it (which clears it first).
"""

from __future__ import annotations

from pathlib import Path

from deploy.spec import SpecError, check_run_name
from storage.lock import LOCK_NAME, WriterLock
from storage.rundir import RunDir


def resolve_run(arg: str | Path, runs_dir: Path) -> RunDir:
    """The run directory ``arg`` names: a path (it has a ``/`` or is a run directory here),
    else a run name in ``runs_dir``.  SpecError if neither holds a run."""
    text = str(arg)
    p = Path(text)
    if "/" in text or RunDir(p).holds_a_run():
        run = RunDir(p)
    else:
        try:
            check_run_name(text)
        except ValueError as exc:
            raise SpecError(str(exc)) from None
        run = RunDir(runs_dir / text)
    if not (run.path / "spec.toml").is_file():
        raise SpecError(
            f"no run at {run.path} (its spec.toml is missing); give a run directory such as "
            f"runs/NAME or a run name in --runs-dir ({runs_dir})"
        )
    return run


def state_of(run: RunDir) -> str:
    """What a run directory holds, in a few words (for a refusal)."""
    try:
        cps = run.read_checkpoints()
    except ValueError:
        return "a run whose checkpoint file is damaged"
    if (run.path / "report.json").is_file():
        return "a finished run"
    if cps:
        return f"a run checkpointed after {max(cps)} episodes"
    return "a run"


def claim_run(
    run: RunDir, *, resume: bool, overwrite: bool = False, command: str | None = None
) -> WriterLock:
    """Take ``run`` for writing (release the returned lock when done): RunInUse naming the
    holder if another process writes it; a run already there is refused unless ``resume``
    (it must be there then) or ``overwrite`` (it is cleared first).  A lock handed down by
    a supervisor is taken as it is: the supervisor made these checks."""
    if resume and overwrite:
        raise SpecError("--resume continues a run and --overwrite starts it again: give one")
    lock = WriterLock(run.path).acquire(command)
    if lock.inherited:
        return lock
    try:
        there = run.holds_a_run()
        if resume and not there:
            raise SpecError(f"nothing to resume: {run.path} holds no run")
        if there and not resume:
            if not overwrite:
                raise SpecError(
                    f"{run.path} already holds {state_of(run)}: `wolfpack up --resume "
                    f"{run.path}` continues it, --overwrite starts it again from nothing, or "
                    "give another --run"
                )
            run.clear(keep=(LOCK_NAME,))
    except BaseException:
        lock.release()
        raise
    return lock
