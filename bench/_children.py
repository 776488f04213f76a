"""One study job in a child process: ``script --child JSON``, its last stdout line as JSON
(the arena study and the arena's second phase run their seeds this way, in parallel)."""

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
