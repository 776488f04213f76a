"""What machine a benchmark ran on, for its table and JSON."""

from __future__ import annotations

import contextlib
import os
import platform
from importlib import metadata
from pathlib import Path


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def machine_info() -> dict:
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "platform": platform.platform(),
        "numpy": _version("numpy"),
        "zenoh": _version("eclipse-zenoh"),
        "loadavg": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
    }


def machine_line(m: dict) -> str:
    load = " ".join(f"{x:.2f}" for x in m["loadavg"] or [])
    return (
        f"{m['cpu']}, {m['cores']} cores ({m['usable_cores']} usable), {m['python']}, "
        f"{m['platform']}, numpy {m['numpy']}, zenoh {m['zenoh']}, load {load}"
    )
