"""The pure-core side of a service: one handler per input key, no I/O, deterministic.

A core is driven live by `services.runtime.node.Node` (Zenoh callbacks) and offline by
`services.runtime.harness` (a recording in stamp order). Both give it the same decoded messages in the same
order, so both produce the same outputs.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import ClassVar

from schemas import Message
from schemas.keys import Stream
from services.runtime.stats import Counts

log = logging.getLogger("fsd.core")

Output = tuple[str, Message]
Handler = Callable[[str, Message], Sequence[Output]]


class ServiceCore:
    """Base class. Subclasses register handlers with ``self.on(stream_or_pattern, handler)`` in __init__.

    ``counts`` holds the core's own named counters (rejections by reason, ...); they appear in the service's
    health message. ``details()`` may add service-specific figures (floats).

    Time-driven work (the control's 10 ms cycle): a core that sets ``tick_period_ns`` > 0 has ``tick(now_ns)``
    called by its node every that many ns of the node's clock (simulated time with [runtime] clock = "sim"),
    in the same thread as its handlers; the outputs are published like a handler's.
    """

    name: ClassVar[str] = "core"

    def __init__(self) -> None:
        self.tick_period_ns = 0
        self._handlers: list[tuple[Stream | None, str, Handler]] = []
        self.counts = Counts()
        self.last_error = ""

    def on(self, stream: Stream | str, handler: Handler) -> None:
        if isinstance(stream, Stream):
            self._handlers.append((stream, stream.pattern, handler))
        else:
            self._handlers.append((None, stream, handler))

    def inputs(self) -> list[str]:
        """Zenoh key expressions this core subscribes to."""
        return [pattern for _, pattern, _ in self._handlers]

    def handler_for(self, key: str) -> Handler | None:
        for stream, pattern, handler in self._handlers:
            if (stream is not None and stream.matches(key)) or pattern == key:
                return handler
        return None

    def handle(self, key: str, msg: Message) -> Sequence[Output]:
        handler = self.handler_for(key)
        if handler is None:
            self.counts["unhandled"] += 1
            return ()
        return handler(key, msg)

    def handle_safely(self, key: str, msg: Message) -> Sequence[Output]:
        """`handle`, the way every driver calls it (the node, the offline harness, the pipeline): an exception
        of the core is counted (``handler_errors``), remembered (``last_error``) and logged with its traceback
        (the first and every 1000th), and the input gives no output. A bug in a core must not end the service,
        the replay or the evaluation, and it must show the same way in all three."""
        try:
            return self.handle(key, msg)
        except Exception as e:
            self._failed("handler_errors", "", e, f"handler failed on {key}")
            return ()

    def tick_safely(self, now_ns: int) -> Sequence[Output]:
        """`tick` with `handle_safely`'s policy (counted as ``tick_errors``)."""
        try:
            return self.tick(now_ns)
        except Exception as e:
            self._failed("tick_errors", "tick: ", e, "tick failed")
            return ()

    def _failed(self, counter: str, prefix: str, e: Exception, what: str) -> None:
        self.counts[counter] += 1
        self.last_error = f"{prefix}{type(e).__name__}: {e}"
        n = self.counts[counter]
        if n == 1 or n % 1000 == 0:
            log.exception("%s: %s (%d so far)", self.name, what, n)

    def reject(self, reason: str, detail: str = "") -> None:
        """Count (and remember) a rejected input; the service keeps running."""
        self.counts[f"rejected.{reason}"] += 1
        self.counts["rejected"] += 1
        if detail:
            self.last_error = f"{reason}: {detail}"

    def tick(self, now_ns: int) -> Sequence[Output]:
        """Periodic work at now_ns (the global time base), when tick_period_ns > 0."""
        return ()

    def details(self) -> dict[str, float]:
        return {}

    def close(self) -> Sequence[Output]:
        """End of input (offline) or shutdown (live): flush what is pending."""
        return ()


class SeqStamper:
    """Per-key sequence numbers of one publisher (header.seq), for gap detection downstream."""

    def __init__(self) -> None:
        self._next: dict[str, int] = {}

    def stamp(self, key: str, msg: Message) -> Message:
        n = self._next.get(key, 0)
        msg.header.seq = n
        self._next[key] = n + 1
        return msg


class GapCounter:
    """Counts missing and repeated seq numbers per input key. A seq of 0 after a higher one is the publisher
    restarted (its SeqStamper starts again): counted in `restarts`, and the key's numbering follows the new one."""

    def __init__(self) -> None:
        self._last: dict[str, int] = {}
        self.gaps = 0
        self.repeats = 0
        self.restarts = 0

    def see(self, key: str, seq: int) -> None:
        last = self._last.get(key)
        if last is not None:
            if seq > last + 1:
                self.gaps += seq - last - 1
            elif seq == 0 < last:
                self.restarts += 1
                self._last[key] = 0
                return
            elif seq <= last:
                self.repeats += 1
        if last is None or seq > last:
            self._last[key] = seq
