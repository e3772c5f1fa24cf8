"""A minimal service: republishes the GNSS time it hears as a heartbeat count, and proves the supervisor.

It exists so that `fsd up` has a real process to supervise on a machine with no sensors; it is also the
smallest example of the core/shell split.
"""

from __future__ import annotations

from collections.abc import Sequence

from schemas import Message, keys
from services.runtime.carconfig import CarConfig
from services.runtime.core import Output, ServiceCore
from services.runtime.node import Source


class HeartbeatCore(ServiceCore):
    name = "heartbeat"

    def __init__(self) -> None:
        super().__init__()
        self.seen = 0
        self.on(keys.GNSS_TIME, self._on_time)

    def _on_time(self, key: str, msg: Message) -> Sequence[Output]:
        self.seen += 1
        return ()

    def details(self) -> dict[str, float]:
        return {"gnss_time_seen": float(self.seen)}


def build(config: CarConfig) -> tuple[ServiceCore, Sequence[Source]]:
    return HeartbeatCore(), ()
