"""`fsd view rec.mcap --web`: rerun's web viewer on loopback, rendered by a real headless Chromium.

Needs a Chromium binary (Debian: `apt-get install -y chromium`); skipped with that reason where there is none.
"""

from __future__ import annotations

import io
import queue
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from schemas.enums import ConeColour
from services.viewer.scene import CONE_RGB
from tests.conftest import PY, free_port, port_open, spawn, stop, wait_for
from tests.viewer.chromium import Chromium, find_chromium

CHROMIUM = find_chromium()
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (Debian: apt-get install -y chromium)")


def _lines(proc: subprocess.Popen) -> queue.Queue:
    q: queue.Queue = queue.Queue()

    def pump() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            q.put(line.rstrip("\n"))

    threading.Thread(target=pump, daemon=True).start()
    return q


def _wait_line(q: queue.Queue, prefix: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            line = q.get(timeout=0.2)
        except queue.Empty:
            continue
        if line.startswith(prefix):
            return line
    raise AssertionError(f"no line starting {prefix!r} within {timeout} s")


def _listeners(port: int) -> set[str]:
    """Local addresses (hex, as in /proc/net/tcp*) listening on port."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        p = Path(table)
        if not p.exists():
            continue
        for row in p.read_text().splitlines()[1:]:
            local, state = row.split()[1], row.split()[3]
            addr, hex_port = local.rsplit(":", 1)
            if state == "0A" and int(hex_port, 16) == port:
                found.add(addr)
    return found


def _cone_pixels(png: bytes) -> tuple[float, int, int]:
    """Pixel std of the page, and pixels near the blue and the yellow cone colours in the track view (left)."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    h, w, _ = img.shape
    track = img[40:h - 40, : int(w * 0.55)]

    def near(rgb: tuple[int, int, int]) -> int:
        return int((np.abs(track - np.array(rgb)).sum(axis=-1) < 70).sum())

    return float(img.std()), near(CONE_RGB[ConeColour.BLUE]), near(CONE_RGB[ConeColour.YELLOW])


def test_web_viewer_renders_the_track_in_headless_chromium(run, tmp_path):
    grpc_port, web_port = free_port(), free_port()
    viewer = spawn([PY, "-m", "services.viewer.cli", "view", str(run.path), "--web", "--grpc-port", str(grpc_port),
                    "--web-port", str(web_port)], stdout=subprocess.PIPE, text=True)
    browser = None
    try:
        lines = _lines(viewer)
        url = _wait_line(lines, "web viewer: ", 30).split(": ", 1)[1]
        assert url.startswith(f"http://127.0.0.1:{web_port}/")
        _wait_line(lines, "{", 30)  # the summary: the whole recording is in the server
        for port in (grpc_port, web_port):
            assert _listeners(port) == {"0100007F"}, f"port {port} must listen on 127.0.0.1 only"
        browser = Chromium(CHROMIUM, tmp_path / "chromium-profile")
        browser.open(url)
        best = (0.0, 0, 0)

        def rendered() -> bool:
            nonlocal best
            png = browser.screenshot()
            if png is None:
                return False
            best = _cone_pixels(png)
            return best[0] > 10 and best[1] > 30 and best[2] > 30

        try:
            wait_for(rendered, timeout=90, poll=2.0, what="cones on the canvas")
        except AssertionError as e:
            raise AssertionError(f"{e}; last screenshot (std, blue px, yellow px) = {best}") from None
    finally:
        if browser is not None:
            browser.close()
        stop(viewer)
    assert viewer.returncode == 0
    wait_for(lambda: not port_open(web_port) and not port_open(grpc_port), timeout=10, what="servers stopped")
