"""The run directory ``runs/<name>/``: what a run leaves behind.

::

    spec.toml                 the resolved spec (re-runnable)
    episodes.jsonl            one line per episode: episode, steps, returns, delivered, ...
    report.json               results: greedy path against the exact optimum, speed, ...
    agent-<id>/snapshot.msgpack          latest snapshot of agent <id>'s learner
    agent-<id>/snapshot-e<episode>.msgpack   every ``snapshots.every`` episodes
    <role>-<id>.stats.json    counters of a process (messages dropped, by reason, ...)
    world-0.checkpoints.json  the world's consistent checkpoints: episodes done -> next tick
    recoveries.jsonl          one line per recovery of the world (rollback, resume, stall)

A consistent checkpoint of episode boundary ``e`` (a multiple of ``snapshots.every``) is the
world's entry for ``e`` plus every agent's ``snapshot-e<e>.msgpack``: agents write theirs
before they acknowledge the episode's end, the world writes its entry after every agent has,
so the world's newest entry is one every agent holds (see the README's recovery contract).

Every file is written atomically (temporary file, fsync, rename), so a reader never sees a
half-written snapshot, even if the writer dies; with the mode of a file created by ``open``
(0666 less the umask, 0644 usually).  One process writes a run directory at a time: the
lock of :mod:`storage.lock`.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

from learner.snapshot import SnapshotError, unpack_snapshot


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``path`` so that it holds the old bytes or the new ones, never a part: a
    temporary file beside it, fsync, rename, fsync of the directory.  OSError naming
    ``path`` if the disk refuses (full, read-only, ...)."""
    try:
        _atomic_write(path, data)
    except OSError as exc:
        raise OSError(exc.errno, f"cannot write {path}: {exc.strerror or exc}") from None


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's is 0600: a file like any other
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def _umask() -> int:
    """This process's umask, read without changing it (os.umask would, for every thread)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


RUN_MARKS = ("spec.toml", "episodes.jsonl", "world-0.checkpoints.json", "report.json")
"""Files that make a directory a run (a service's cache or a lock file alone do not)."""


class RunDir:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @property
    def name(self) -> str:
        return self.path.name

    def holds_a_run(self) -> bool:
        """Whether a run has been written here (its spec, episodes, checkpoints, report or
        snapshots), as opposed to a directory that is missing, empty or holds only a lock."""
        if any((self.path / m).is_file() for m in RUN_MARKS):
            return True
        return any(self.path.glob("agent-*/snapshot*.msgpack"))

    def clear(self, keep: tuple[str, ...] = ()) -> None:
        """Remove everything in the directory but the names in ``keep`` (``--overwrite``)."""
        if not self.path.is_dir():
            return
        for p in self.path.iterdir():
            if p.name in keep:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()

    def agent_dir(self, agent_id: int) -> Path:
        return self.path / f"agent-{agent_id}"

    def snapshot_path(self, agent_id: int, episode: int | None = None) -> Path:
        name = "snapshot.msgpack" if episode is None else f"snapshot-e{episode:06d}.msgpack"
        return self.agent_dir(agent_id) / name

    def write_snapshot(self, agent_id: int, data: bytes, episode: int | None = None) -> Path:
        """Write the latest snapshot; with ``episode`` also keep a numbered copy."""
        if episode is not None:
            atomic_write(self.snapshot_path(agent_id, episode), data)
        p = self.snapshot_path(agent_id)
        atomic_write(p, data)
        return p

    def read_snapshot(self, agent_id: int, episode: int | None = None) -> bytes:
        """The bytes of a snapshot file, checked: SnapshotError naming the file and what is
        wrong with it (truncated, corrupt, a field of the wrong size, ...)."""
        p = self.snapshot_path(agent_id, episode)
        if not p.is_file():
            raise FileNotFoundError(f"no snapshot for agent {agent_id}: {p} is missing")
        data = p.read_bytes()
        try:
            unpack_snapshot(data)
        except SnapshotError as exc:
            raise SnapshotError(f"{p}: {exc}") from None
        return data

    # -- the world's checkpoints ---------------------------------------------------------
    @property
    def checkpoints_path(self) -> Path:
        return self.path / "world-0.checkpoints.json"

    def read_checkpoints(self) -> dict[int, int]:
        """{episodes done: first tick after them} of the world's checkpoints ({} if none
        yet); CheckpointError naming the file and the field if the file is damaged."""
        p = self.checkpoints_path
        if not p.is_file():
            return {}
        try:
            doc = json.loads(p.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise CheckpointError(f"{p}: not JSON ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != CHECKPOINTS_FORMAT:
            raise CheckpointError(f"{p}: format is not {CHECKPOINTS_FORMAT!r}")
        if doc.get("version") != 1:
            raise CheckpointError(f"{p}: version {doc.get('version')!r}, this build reads 1")
        entries = doc.get("checkpoints")
        if not isinstance(entries, list):
            raise CheckpointError(f"{p}: checkpoints must be a list")
        out: dict[int, int] = {}
        for i, c in enumerate(entries):
            for key in ("episode", "tick"):
                v = c.get(key) if isinstance(c, dict) else None
                if v.__class__ is not int or v < 0:
                    raise CheckpointError(
                        f"{p}: checkpoints[{i}].{key} must be a non-negative integer, got {v!r}"
                    )
            out[c["episode"]] = c["tick"]
        return out

    def write_checkpoint(self, episode: int, tick: int) -> None:
        """Add the world's checkpoint after ``episode`` episodes (atomically: a crash while
        writing leaves the previous file whole)."""
        cps = self.read_checkpoints()
        cps = {e: t for e, t in cps.items() if e < episode}  # a replay rewrites what follows
        cps[episode] = tick
        doc = {
            "format": CHECKPOINTS_FORMAT,
            "version": 1,
            "checkpoints": [{"episode": e, "tick": t} for e, t in sorted(cps.items())],
        }
        atomic_write(self.checkpoints_path, (json.dumps(doc, indent=1) + "\n").encode())

    def append_recovery(self, event: dict) -> None:
        with (self.path / "recoveries.jsonl").open("a") as f:
            f.write(json.dumps(event, sort_keys=True) + "\n")

    def read_recoveries(self) -> list[dict]:
        p = self.path / "recoveries.jsonl"
        if not p.is_file():
            return []
        return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]

    def write_spec(self, toml_text: str) -> None:
        atomic_write(self.path / "spec.toml", toml_text.encode())

    def write_json(self, name: str, obj: object) -> Path:
        p = self.path / name
        atomic_write(p, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())
        return p

    def write_stats(self, role: str, ident: int | str, stats: dict) -> Path:
        return self.write_json(f"{role}-{ident}.stats.json", stats)

    def episodes_writer(self, keep: int = 0) -> EpisodeLog:
        return EpisodeLog(self.path / "episodes.jsonl", keep)

    def read_episodes(self) -> list[dict]:
        p = self.path / "episodes.jsonl"
        if not p.is_file():
            raise FileNotFoundError(f"{p} is missing")
        return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


CHECKPOINTS_FORMAT = "wolfpack.world-checkpoints"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used, naming the file and the field."""


class EpisodeLog:
    """One JSON line per episode, flushed as it goes.  ``keep`` > 0 continues an existing
    log after its first ``keep`` lines (a resumed run)."""

    def __init__(self, path: Path, keep: int = 0) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._f = None
        self.truncate(keep)

    def truncate(self, keep: int) -> None:
        """Keep the first ``keep`` episodes only (a rollback to a checkpoint)."""
        lines = []
        if keep and self.path.is_file():
            lines = [x for x in self.path.read_text().splitlines() if x.strip()][:keep]
            if len(lines) < keep:
                raise CheckpointError(
                    f"{self.path}: holds {len(lines)} episodes, the checkpoint needs {keep}"
                )
        if self._f is not None:
            self._f.close()
        atomic_write(self.path, "".join(x + "\n" for x in lines).encode())
        self._f = self.path.open("a", buffering=1)

    def append(self, record: dict) -> None:
        self._f.write(json.dumps(record, sort_keys=True) + "\n")

    def close(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()

    def __enter__(self) -> EpisodeLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
