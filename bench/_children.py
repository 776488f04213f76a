"""One study job in a child process: ``script --child JSON``, its last stdout line as JSON
(the arena study and the arena's second phases run their seeds this way, in parallel), and
the study's rows written with the command, wall time and machine."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_child(script: str | Path, job: dict) -> dict:
    """Run ``script --child <job as JSON>`` with the project on PYTHONPATH; its result."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    cmd = [sys.executable, str(Path(script).resolve()), "--child", json.dumps(job)]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"child {job} failed ({proc.returncode}), its stderr above")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def write_rows(out: Path, script: str, wall: float, before: dict, rows: list) -> None:
    """``out`` as JSON: the command line that ran ``script``, its wall time, the machine
    before (``before``) and now, and ``rows``."""
    from _machine import machine_info

    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "command": " ".join(["python", f"bench/{Path(script).name}", *sys.argv[1:]]),
        "wall_seconds": round(wall, 1), "machine_before": before,
        "machine_after": machine_info(), "rows": rows}, indent=1))  # fmt: skip
