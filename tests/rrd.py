"""Reading Rerun recordings back in tests, with Rerun's own reader and CLI."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import rerun.chunk


@dataclass
class Entity:
    components: set[str] = field(default_factory=set)
    timelines: set[str] = field(default_factory=set)
    rows: int = 0
    static: bool = False
    batches: list = field(default_factory=list)  # pyarrow record batches of temporal chunks

    def column(self, name: str) -> list:
        """Every value of a column (index or component) over the entity's temporal rows,
        sorted by the tick timeline if it has one."""
        rows = []
        for rb in self.batches:
            if name not in rb.schema.names:
                continue
            keys = rb.column("tick").to_pylist() if "tick" in rb.schema.names else None
            vals = rb.column(name).to_pylist()
            rows += list(zip(keys or range(len(vals)), vals, strict=True))
        return [v for _, v in sorted(rows, key=lambda kv: kv[0])]


def read(path: Path) -> dict[str, Entity]:
    """Entity path -> what the recording holds for it (recording stores only)."""
    out: dict[str, Entity] = defaultdict(Entity)
    for chunk in rerun.chunk.RrdReader(path).stream():
        rb = chunk.to_record_batch()
        e = out[chunk.entity_path]
        e.components |= {n for n in rb.schema.names if ":" in n}
        e.timelines |= set(chunk.timeline_names)
        e.rows += chunk.num_rows
        if chunk.is_static:
            e.static = True
        else:
            e.batches.append(rb)
    return dict(out)


def verify(path: Path) -> subprocess.CompletedProcess:
    """``rerun rrd verify`` on the file (the CLI that ships with rerun-sdk)."""
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or "rerun"
    return subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
