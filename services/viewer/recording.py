"""`fsd view run.mcap`: a recording through the same scene, in log-time order (the order it was received)."""

from __future__ import annotations

import os
import struct
import threading

from mcap.exceptions import McapError

from services.recorder.mcap_io import read_records
from services.viewer import ViewerError
from services.viewer.output import Output
from services.viewer.scene import Scene


def view_recording(path: str | os.PathLike, scene: Scene, out: Output, stop: threading.Event | None = None) -> int:
    """Feed every record of an MCAP file to scene and out; returns the number of records read."""
    if not os.path.isfile(path):
        raise ViewerError(f"{path}: no such recording")
    out.apply(scene.static_calls())
    n = 0
    try:
        for rec in read_records(path):
            if stop is not None and stop.is_set():
                break
            out.apply(scene.feed(rec.key, rec.payload))
            n += 1
    except (OSError, ValueError, EOFError, struct.error, McapError) as e:  # a truncated or foreign file
        raise ViewerError(f"{path}: not a readable MCAP recording ({type(e).__name__}: {e})") from e
    return n
