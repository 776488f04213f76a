"""What the approximator service keeps on disk: ``runs/<name>/approximator/``.

::

    info.msgpack                  the world's ``info`` message (observation and action spaces)
    snapshots/agent-<id>.msgpack  the latest ``snapshot`` message received from agent <id>
    models/<method>.msgpack       the latest fitted model of each method (approximator.models)
    models.json                   per method: version, samples, accuracy, seconds, options

Snapshots are cached as they arrive on the bus, so the service can fit (and be restarted,
and refit) after the agents have left and their queryables are gone.  Every file is written
atomically (``storage.rundir.atomic_write``).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from approximator.base import ModelError
from approximator.models import load_model
from bus.codec import MessageError
from bus.run import SnapshotMsg, WorldInfo
from storage.rundir import atomic_write

log = logging.getLogger("wolfpack.approximator")


class ModelStore:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    # -- world info -----------------------------------------------------------------------
    def save_info(self, info_bytes: bytes) -> None:
        atomic_write(self.path / "info.msgpack", info_bytes)

    def load_info(self) -> WorldInfo | None:
        p = self.path / "info.msgpack"
        if not p.is_file():
            return None
        try:
            return WorldInfo.decode(p.read_bytes())
        except MessageError as exc:
            log.warning("ignoring %s: %s", p, exc)
            return None

    # -- snapshots ------------------------------------------------------------------------
    def snapshot_path(self, agent: int) -> Path:
        return self.path / "snapshots" / f"agent-{agent}.msgpack"

    def save_snapshot(self, msg_bytes: bytes, agent: int) -> None:
        atomic_write(self.snapshot_path(agent), msg_bytes)

    def clear_snapshots(self) -> None:
        d = self.path / "snapshots"
        for p in d.glob("agent-*.msgpack") if d.is_dir() else []:
            p.unlink(missing_ok=True)

    def load_snapshots(self) -> dict[int, SnapshotMsg]:
        out = {}
        d = self.path / "snapshots"
        for p in sorted(d.glob("agent-*.msgpack")) if d.is_dir() else []:
            try:
                msg = SnapshotMsg.decode(p.read_bytes())
            except MessageError as exc:
                log.warning("ignoring %s: %s", p, exc)
                continue
            out[msg.agent] = msg
        return out

    # -- models ---------------------------------------------------------------------------
    def save_model(self, method: str, model_bytes: bytes, record: dict) -> None:
        atomic_write(self.path / "models" / f"{method}.msgpack", model_bytes)
        records = self.load_records()
        records[method] = record
        atomic_write(
            self.path / "models.json",
            (json.dumps(records, indent=2, sort_keys=True) + "\n").encode(),
        )

    def load_records(self) -> dict:
        p = self.path / "models.json"
        if not p.is_file():
            return {}
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            log.warning("ignoring %s: %s", p, exc)
            return {}

    def load_models(self) -> dict[str, tuple[object, dict]]:
        """{method: (model, record)} of every model that reads back."""
        out = {}
        for method, record in self.load_records().items():
            p = self.path / "models" / f"{method}.msgpack"
            try:
                out[method] = (load_model(p.read_bytes()), record)
            except (OSError, ModelError) as exc:
                log.warning("cannot reload the %s model from %s: %s", method, p, exc)
        return out
