"""Periodic health publication shared by the node shell and the recorder."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import zenoh

from schemas import Header, encode, keys
from schemas.messages import Health
from services.common.timebase import unix_to_gps_ns
from services.runtime.core import SeqStamper


def make_health(service: str, started_monotonic: float, **fields: object) -> Health:
    return Health(
        header=Header(stamp=unix_to_gps_ns(time.time_ns())),
        service=service,
        pid=os.getpid(),
        uptime_s=time.monotonic() - started_monotonic,
        **fields,  # type: ignore[arg-type]
    )


class HealthPublisher(threading.Thread):
    """Publishes ``build()`` on fsd/health/<service> every period until ``stop`` is set."""

    def __init__(self, session: zenoh.Session, service: str, build: Callable[[], Health],
                 stop: threading.Event, period_s: float = 1.0) -> None:
        super().__init__(name=f"{service}-health", daemon=True)
        self.key = keys.HEALTH.key(service=service)
        self.pub = session.declare_publisher(self.key)
        self.build, self.stop, self.period_s = build, stop, period_s
        self.seq = SeqStamper()

    def run(self) -> None:
        while not self.stop.wait(self.period_s):
            h = self.build()
            self.seq.stamp(self.key, h)
            self.pub.put(encode(h, self.key))
