"""The live viewer: a Zenoh subscriber on fsd/** whose samples are queued and shown from the caller's thread.

Zenoh delivers on its own threads; the queue is bounded (drop-newest when full, counted) so a slow viewer
never stalls the session or grows without limit.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import zenoh

from schemas import keys
from services.viewer.linkwatch import LinkWatch
from services.viewer.output import Output
from services.viewer.scene import Scene


@dataclass
class LiveStats:
    received: int = 0
    dropped: int = 0
    shown: int = 0


class LiveFeed:
    def __init__(self, session: zenoh.Session, keyexpr: str = keys.EVERYTHING, max_queue: int = 50_000) -> None:
        self.session = session
        self.keyexpr = keyexpr
        self.queue: queue.Queue[tuple[str, bytes]] = queue.Queue(max_queue)
        self.stats = LiveStats()
        self._sub: zenoh.Subscriber | None = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.stats.received += 1
        try:
            self.queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            self.stats.dropped += 1

    def start(self) -> None:
        self._sub = self.session.declare_subscriber(self.keyexpr, self._on_sample)

    def stop(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None

    def batch(self, limit: int, timeout_s: float = 0.1) -> list[tuple[str, bytes]]:
        """What is queued, up to `limit` samples, after waiting up to timeout_s for the first ([] when none came)."""
        try:
            items = [self.queue.get(timeout=timeout_s)]
        except queue.Empty:
            return []
        while len(items) < limit:
            try:
                items.append(self.queue.get_nowait())
            except queue.Empty:
                break
        return items


def view_live(feed: LiveFeed, scene: Scene, out: Output, stop: threading.Event, *, count: int | None = None,
              duration: float | None = None, batch: int = 2000) -> LiveStats:
    """Show samples until stop is set, count samples were shown, or duration seconds passed."""
    out.apply(scene.static_calls())
    feed.start()
    t_end = time.monotonic() + duration if duration else None
    link = LinkWatch()  # says on /log/link when the state is stale or downsampled
    try:
        while not stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            if count is not None and feed.stats.shown >= count:
                break
            out.apply(link.check(time.monotonic_ns()))
            for key, payload in feed.batch(batch):
                link.seen(key, payload, time.monotonic_ns())
                out.apply(scene.feed(key, payload))
                feed.stats.shown += 1
                if count is not None and feed.stats.shown >= count:
                    break
    finally:
        feed.stop()
    return feed.stats
