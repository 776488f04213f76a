"""Running a study's runs: on worker processes of this machine
(``concurrent.futures.ProcessPoolExecutor``) or on a Dask distributed cluster (a
``LocalCluster`` of worker processes, or an existing scheduler), each finished run's result
written at once as its own file, so a study stopped at any point keeps every run it finished.

::

    OUT/study.toml                  the study file as it was run
    OUT/cells/<cell>/spec.toml      each cell's resolved spec (``wolfpack train --local
                                    --spec ... --seed N --episodes E`` trains the same run)
    OUT/runs/<cell>/seed-<N>.json   each finished run (written to a temporary name, then
                                    renamed: a file there is whole)

A result file is kept (``--resume``) only if its key (spec, seed, budget, checks) is the run's
own; anything else is run again.  Results do not depend on the engine, the number of jobs or
the order runs finish in: each is a function of its job alone.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from study.design import Study, StudyError
from study.run import job_key, run_job

log = logging.getLogger("wolfpack.study")
ENGINES = ("processes", "dask")


def jobs_of(study: Study) -> list[dict]:
    checks = study.checks()
    return [
        {
            "cell": c.id,
            "spec_text": c.spec_text,
            "seed": s,
            "episodes": study.episodes,
            "checks": checks,
        }
        for c, s in study.runs()
    ]


def result_path(out: Path, job: dict) -> Path:
    return out / "runs" / job["cell"] / f"seed-{job['seed']}.json"


def read_result(out: Path, job: dict) -> dict | None:
    """The run's kept result, or None (absent, unreadable, or of another key)."""
    p = result_path(out, job)
    try:
        r = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    want = job_key(job["spec_text"], job["seed"], job["episodes"], job["checks"])
    return r if isinstance(r, dict) and r.get("key") == want else None


def write_result(out: Path, job: dict, result: dict) -> None:
    """Atomically: a temporary file in the same folder, flushed, then renamed."""
    p = result_path(out, job)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(result, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, p)


def prepare(study: Study, out: Path, *, resume: bool) -> None:
    """The output folder: a fresh one, or (``resume``) one this study ran in before."""
    kept = list((out / "runs").glob("*/seed-*.json")) if out.is_dir() else []
    if kept and not resume:
        raise StudyError(
            f"{out} holds {len(kept)} run results already: --resume keeps the "
            "finished ones, or give another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(study.path, out / "study.toml")
    for c in study.cells:
        d = out / "cells" / c.id
        d.mkdir(parents=True, exist_ok=True)
        (d / "spec.toml").write_text(c.spec_text)


def run_study(
    study: Study,
    out: Path,
    *,
    jobs: int = 2,
    engine: str = "processes",
    resume: bool = False,
    scheduler: str | None = None,
    progress: bool = True,
) -> tuple[list[dict], dict]:
    """Run every run of ``study`` not yet kept in ``out``; (every result in the study's
    order, what the engine did: kept, ran, wall seconds)."""
    if engine not in ENGINES:
        raise StudyError(f"engine {engine!r}: one of {', '.join(ENGINES)}")
    if jobs < 1:
        raise StudyError(f"--jobs must be >= 1, got {jobs}")
    prepare(study, out, resume=resume)
    all_jobs = jobs_of(study)
    todo = [j for j in all_jobs if read_result(out, j) is None]
    kept = len(all_jobs) - len(todo)
    bar = Progress(study.name, len(all_jobs), kept) if progress else None
    t0 = time.perf_counter()

    def done(job: dict, result: dict) -> None:
        write_result(out, job, result)
        if bar is not None:
            bar.advance(f"{job['cell']} seed {job['seed']}")

    try:
        if todo:
            run = _run_processes if engine == "processes" else _run_dask
            run(todo, done, jobs=jobs, scheduler=scheduler)
    finally:
        if bar is not None:
            bar.close()
    results = [read_result(out, j) for j in all_jobs]
    missing = [j for j, r in zip(all_jobs, results, strict=True) if r is None]
    if missing:
        raise RuntimeError(
            f"{len(missing)} runs left no result (first: {missing[0]['cell']} "
            f"seed {missing[0]['seed']})"
        )
    info = {
        "engine": engine,
        "jobs": jobs,
        "runs": len(all_jobs),
        "kept": kept,
        "ran": len(todo),
        "wall_seconds": round(time.perf_counter() - t0, 2),
    }
    return results, info  # type: ignore[return-value]


def _run_processes(todo: list[dict], done: Callable, *, jobs: int, scheduler=None) -> None:
    """Worker processes of this machine, started with ``spawn`` (the command's process may
    hold imported Zenoh and torch: nothing is forked)."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    if scheduler is not None:
        raise StudyError("--scheduler is for --engine dask")
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx)
    try:
        pending = {pool.submit(run_job, j): j for j in todo}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                done(pending.pop(f), f.result())
    except BaseException:
        _stop(pool)
        raise
    pool.shutdown()


def _stop(pool) -> None:
    """Ctrl-C or a failed run: cancel what has not started and end our own worker processes
    (by their ids: the children this process started), so nothing is left running."""
    pool.shutdown(wait=False, cancel_futures=True)
    for p in multiprocessing.active_children():
        p.terminate()
    for p in multiprocessing.active_children():
        p.join(timeout=5)


def _run_dask(todo: list[dict], done: Callable, *, jobs: int, scheduler=None) -> None:
    """Dask distributed: ``scheduler`` (an address, ``tcp://HOST:PORT``: an existing cluster
    whose workers have this project installed), else a ``LocalCluster`` of ``jobs`` worker
    processes of one thread each on loopback."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise StudyError(
            "--engine dask needs the study extra: pip install 'wolfpack[study]'"
        ) from None
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(
            n_workers=jobs,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=logging.WARNING,
        )
    client = Client(cluster if cluster is not None else scheduler)
    futures = []
    try:
        futures = [
            client.submit(run_job, j, pure=False, key=f"run-{j['cell']}-{j['seed']}") for j in todo
        ]
        by_key = {f.key: j for f, j in zip(futures, todo, strict=True)}
        for f in as_completed(futures):
            done(by_key[f.key], f.result())
    except BaseException:
        client.cancel(futures)
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


class Progress:
    """Runs done of the study: a tqdm bar on a terminal; otherwise a line every ``every``
    seconds (and at the end), never a redraw."""

    def __init__(self, name: str, total: int, kept: int, every: float = 5.0) -> None:
        self.name, self.total, self.n, self.kept = name, total, kept, kept
        self.t0 = time.perf_counter()
        self.last = ""
        self._bar = None
        self._stop = threading.Event()
        if sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(
                total=total, initial=kept, unit="run", desc=f"study {name}", dynamic_ncols=True
            )
        else:
            self._every = every
            self._thread = threading.Thread(target=self._lines, daemon=True)
            self._thread.start()

    def advance(self, what: str) -> None:
        self.n += 1
        self.last = what
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix_str(what, refresh=False)

    def line(self) -> str:
        dt = time.perf_counter() - self.t0
        ran = self.n - self.kept
        eta = dt / ran * (self.total - self.n) if ran else None
        return (
            f"study {self.name}: {self.n}/{self.total} runs ({self.kept} kept), "
            f"{dt:.0f} s"
            + (f", about {eta:.0f} s left" if eta is not None else "")
            + (f"; last: {self.last}" if self.last else "")
        )

    def _lines(self) -> None:
        while not self._stop.wait(self._every):
            print(self.line(), file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        else:
            self._stop.set()
            print(self.line(), file=sys.stderr, flush=True)


def iter_rows(study: Study, results: Iterable[dict]) -> Iterable[dict]:
    """Every row of every result with the run's identity in front: study, cell, its label,
    spec, variant, the swept keys' values, seed."""
    cells = {c.id: c for c in study.cells}
    for r in results:
        c = cells[r["cell"]]
        head = {
            "study": study.name,
            "cell": c.id,
            "label": c.label,
            "spec": c.spec_name,
            "variant": c.variant or "",
            **{k: c.value(k) for k in study.swept},
            "seed": r["seed"],
        }
        for row in r["rows"]:
            yield {**head, **row}
