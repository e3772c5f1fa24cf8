"""Where the scene goes: a rerun recording stream with any of a native viewer, the web viewer and an .rrd file.

Servers run as the ``rerun`` CLI bound to 127.0.0.1 (the SDK's own serve_grpc/serve_web_viewer bind every
interface); the SDK streams to them over gRPC. The native viewer is detached and outlives ``fsd view``; the web
server is a child of this process and stops with it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.parse
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from services.common.timebase import gps_to_unix_ns
from services.runtime.loopback import HOST, free_port, port_open
from services.viewer import ViewerError
from services.viewer.scene import LogCall

TIMELINE = "stamp"
APP_ID = "fsd"
LOOPBACK = HOST


def rerun_executable() -> str:
    """The rerun binary shipped with rerun-sdk (run directly: `python -m rerun` is a wrapper that would orphan it
    when stopped)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli

        base = Path(rerun_cli.__file__).parent
        for cand in (base / "Rerun.app" / "Contents" / "MacOS" / "Rerun", base / "rerun", base / "rerun.exe"):
            if cand.is_file():
                return str(cand)
    except ImportError:
        pass
    exe = shutil.which("rerun")
    if exe is None:
        raise ViewerError("the rerun binary was not found (is rerun-sdk installed?)")
    return exe


def blueprint() -> rrb.Blueprint:
    """Track on the left; speeds, yaw rate, errors and logs on the right; rates and health in tabs."""
    plots = [rrb.TimeSeriesView(origin=f"/plots/{p}", name=p) for p in ("speed", "yaw_rate", "slip_angle", "error")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="track (enu)"),
            rrb.Vertical(
                rrb.Tabs(*plots, rrb.TimeSeriesView(origin="/plots/heading", name="heading")),
                rrb.Tabs(rrb.TimeSeriesView(origin="/plots/rates", name="rates"),
                         rrb.TimeSeriesView(origin="/health", name="health"),
                         rrb.TextLogView(origin="/log", name="log")),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _wait_port(port: int, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ViewerError(f"rerun exited with {proc.returncode} before listening on {LOOPBACK}:{port}")
        if port_open(port):
            return
        time.sleep(0.05)
    raise ViewerError(f"rerun did not listen on {LOOPBACK}:{port} within {timeout} s")


def has_display() -> bool:
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@dataclass(slots=True)
class WebServer:
    """`rerun --serve-web` on loopback: a gRPC proxy the SDK streams into and the web viewer's HTTP server."""

    proc: subprocess.Popen
    grpc_port: int
    web_port: int

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{LOOPBACK}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        return f"http://{LOOPBACK}:{self.web_port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"

    def stop(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                return
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(5)


def start_web(grpc_port: int | None = None, web_port: int | None = None, timeout: float = 20.0) -> WebServer:
    grpc_port = grpc_port or free_port()
    web_port = web_port or free_port()
    proc = subprocess.Popen(
        [rerun_executable(), "--serve-web", "--bind", LOOPBACK, "--port", str(grpc_port),
         "--web-viewer-port", str(web_port), "--server-memory-limit", "25%"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, start_new_session=True)
    server = WebServer(proc, grpc_port, web_port)
    try:
        _wait_port(grpc_port, proc, timeout)
        _wait_port(web_port, proc, timeout)
    except ViewerError:
        server.stop()
        raise
    return server


def spawn_native(port: int | None = None, timeout: float = 20.0) -> str:
    """Start the native viewer (detached) listening on loopback; returns the gRPC URL to stream to."""
    port = port or free_port()
    proc = subprocess.Popen([rerun_executable(), "--bind", LOOPBACK, "--port", str(port), "--expect-data-soon"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    _wait_port(port, proc, timeout)
    return f"rerun+http://{LOOPBACK}:{port}/proxy"


class Output:
    """Applies LogCalls to one recording stream; stamps (GPS ns) go on the timestamp timeline ``stamp``."""

    def __init__(self, *, save: str | os.PathLike | None = None, grpc_urls: Iterable[str] = (),
                 recording_id: str | None = None, log_time: bool = True) -> None:
        sinks: list = [rr.GrpcSink(u) for u in grpc_urls]
        if save is not None:
            sinks.append(rr.FileSink(str(save)))
        if not sinks:
            raise ViewerError("no output: give a file to save, a viewer, or both")
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.rec.set_log_time_enabled(log_time)
        self.rec.set_log_tick_enabled(False)
        self.logged = 0

    def apply(self, calls: Iterable[LogCall]) -> int:
        n = 0
        for c in calls:
            if c.stamp is None:
                self.rec.log(c.path, c.entity, static=True)
            else:
                self.rec.set_time(TIMELINE, timestamp=np.datetime64(gps_to_unix_ns(c.stamp), "ns"))
                self.rec.log(c.path, c.entity)
            n += 1
        self.logged += n
        return n

    def close(self) -> None:
        """Flush everything and finish the sinks (an .rrd gets its footer)."""
        self.rec.flush()
        self.rec.disconnect()
