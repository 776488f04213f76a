"""The run directory ``runs/<name>/``: what a run leaves behind.

::

    spec.toml                 the resolved spec (re-runnable)
    episodes.jsonl            one line per episode: episode, steps, returns, delivered, ...
    report.json               results: greedy path against the exact optimum, speed, ...
    agent-<id>/snapshot.msgpack          latest snapshot of agent <id>'s learner
    agent-<id>/snapshot-e<episode>.msgpack   every ``snapshots.every`` episodes
    <role>-<id>.stats.json    counters of a process (messages dropped, by reason, ...)

Every file is written atomically (temporary file, fsync, rename), so a reader never sees a
half-written snapshot, even if the writer dies.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from learner.snapshot import SnapshotError, unpack_snapshot


def atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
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


class RunDir:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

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

    def write_spec(self, toml_text: str) -> None:
        atomic_write(self.path / "spec.toml", toml_text.encode())

    def write_json(self, name: str, obj: object) -> Path:
        p = self.path / name
        atomic_write(p, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())
        return p

    def write_stats(self, role: str, ident: int | str, stats: dict) -> Path:
        return self.write_json(f"{role}-{ident}.stats.json", stats)

    def episodes_writer(self) -> EpisodeLog:
        return EpisodeLog(self.path / "episodes.jsonl")

    def read_episodes(self) -> list[dict]:
        p = self.path / "episodes.jsonl"
        if not p.is_file():
            raise FileNotFoundError(f"{p} is missing")
        return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


class EpisodeLog:
    """Appends one JSON line per episode, flushed as it goes."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = path.open("w", buffering=1)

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
