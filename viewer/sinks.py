"""Where the viewer's recording goes: a file, Rerun's web viewer served from this process, a
running Rerun viewer or gRPC server elsewhere; any of them at once."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import quote

if TYPE_CHECKING:
    import rerun as rr

log = logging.getLogger("wolfpack.viewer")

APPLICATION_ID = "wolfpack"


@dataclass(frozen=True)
class Sinks:
    save: Path | None = None  # --save FILE.rrd
    serve_web: bool = False  # --serve-web
    web_port: int = 9090
    grpc_port: int = 9876
    connect: tuple[str, ...] = ()  # --connect-viewer URL (repeatable)
    memory_limit: str = "1GiB"  # what the served gRPC server buffers for late browsers

    def __post_init__(self) -> None:
        if self.save is None and not self.serve_web and not self.connect:
            raise ValueError("no sink: give --save FILE.rrd, --serve-web or --connect-viewer URL")
        for url in self.connect:
            if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
                raise ValueError(
                    f"--connect-viewer {url!r}: expected rerun+http://HOST:PORT/proxy "
                    "(the address a Rerun viewer or `rerun --serve-grpc` prints)"
                )


QUIET_FILE_SINK = "re_log_encoding::rrd::file_sink=error"
"""Rerun's log filter for its file sink: our recordings are streamed without a footer on
purpose (finalize_recording adds it), so its warning that they have none is noise."""


def quiet_rerun_file_sink() -> None:
    """Before rerun is imported (its Rust logger reads RUST_LOG once): keep the file sink's
    footer warning out of the output, unless the user set RUST_LOG."""
    import os

    os.environ.setdefault("RUST_LOG", f"warn,{QUIET_FILE_SINK}")


def open_recording(run: str, sinks: Sinks) -> tuple[rr.RecordingStream, list[str]]:
    """A recording of run ``run`` streaming to every sink; returns it and what to tell the
    user (the web viewer's address, the file)."""
    import rerun as rr  # here, not at import: `wolfpack viewer` checks its bus first

    rec = rr.RecordingStream(APPLICATION_ID, recording_id=run)
    out, notes = [], []
    if sinks.save is not None:
        sinks.save.parent.mkdir(parents=True, exist_ok=True)
        # Streamed without a footer: a footer's per-chunk index stays in memory as long as the
        # sink lives (about 30 MiB per 1,000 grid episodes here, without bound for a long
        # run); finalize_recording adds it when the viewer stops.
        out.append(rr.FileSink(str(sinks.save), write_footer=False))
        notes.append(f"recording to {sinks.save}")
    server = None
    if sinks.serve_web:
        server = rr.GrpcServerSink(port=sinks.grpc_port, server_memory_limit=sinks.memory_limit)
        out.append(server)
    for url in sinks.connect:
        out.append(rr.GrpcSink(url))
        notes.append(f"streaming to {url}")
    rec.set_sinks(*out)
    if server is not None:
        uri = server.uri.replace("0.0.0.0", "127.0.0.1")  # it listens on every interface
        rr.serve_web_viewer(web_port=sinks.web_port, open_browser=False, connect_to=uri)
        notes.append(f"web viewer: http://127.0.0.1:{sinks.web_port}/?url={quote(uri, safe='')}")
        notes.append(f"native viewer: rerun --connect {uri}")
    return rec, notes


FINALIZE_MAX_BYTES = 2**30
"""Recordings larger than this are left without a footer (adding one loads the file)."""


def finalize_recording(path: Path) -> bool:
    """Give a streamed recording its footer (chunk manifest), which ``rerun rrd verify`` and
    fast random access want: ``rerun rrd merge`` rewrites it, chunks unchanged (about 2 s
    for a 2,000-episode grid run).  Returns False, and says why, when the file is left as
    streamed (still a valid recording for the Rerun viewer)."""
    import shutil
    import subprocess
    import sys

    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if not path.is_file():
        return False
    size = path.stat().st_size
    if exe is None or size > FINALIZE_MAX_BYTES:
        why = "no rerun CLI" if exe is None else f"{size / 2**30:.1f} GiB"
        log.warning(
            "%s is left without a footer (%s); `rerun rrd merge %s -o OUT.rrd` adds one",
            path,
            why,
            path,
        )
        return False
    tmp = path.with_name(path.name + ".merging")
    r = subprocess.run(
        [exe, "rrd", "merge", str(path), "-o", str(tmp)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if r.returncode != 0 or not tmp.is_file():
        tmp.unlink(missing_ok=True)
        log.warning("could not add a footer to %s: %s", path, r.stderr.strip()[-300:])
        return False
    tmp.replace(path)
    return True
