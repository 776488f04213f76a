"""Where the viewer's recording goes: a file, Rerun's web viewer served from this process, a
running Rerun viewer or gRPC server elsewhere; any of them at once."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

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


def open_recording(run: str, sinks: Sinks) -> tuple[rr.RecordingStream, list[str]]:
    """A recording of run ``run`` streaming to every sink; returns it and what to tell the
    user (the web viewer's address, the file)."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=run)
    out, notes = [], []
    if sinks.save is not None:
        sinks.save.parent.mkdir(parents=True, exist_ok=True)
        out.append(rr.FileSink(str(sinks.save)))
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
