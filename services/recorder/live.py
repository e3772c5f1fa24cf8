"""`fsd record`: every sample of the chosen key expressions into MCAP, payload bytes untouched.

The Zenoh callback only appends (key, bytes, receive time) to a deque; a writer thread reads the header
(stamp, seq) and writes MCAP. Nothing is decoded beyond the header, which keeps it lossless at high rates.
The receive time (MCAP log_time: replay pacing, the lidar's latency figures) is read from `clock`
(services/runtime/clock.py): the host clock, or the simulator's time (`fsd record --clock sim`, `fsd run`).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Sequence

import zenoh

from schemas import keys
from services.recorder.mcap_io import McapSink, record_from_sample
from services.runtime import clock as runtime_clock
from services.runtime.core import GapCounter
from services.runtime.health import HealthPublisher, make_health
from services.runtime.stats import RateMeter

log = logging.getLogger("fsd.record")


class LiveRecorder:
    name = "recorder"

    def __init__(self, session: zenoh.Session, out: str, keyexprs: Sequence[str] = (keys.EVERYTHING,),
                 compression: str = "lz4", metadata: dict | None = None,
                 clock: runtime_clock.Clock | None = None) -> None:
        self.session = session
        self.clock = clock or runtime_clock.current()
        self.keyexprs = list(keyexprs) or [keys.EVERYTHING]
        self.sink = McapSink(out, compression=compression, metadata=metadata)
        self._q: collections.deque = collections.deque()
        self._wake = threading.Event()
        self.stop_event = threading.Event()
        self._done = threading.Event()
        self.received = 0
        self.bytes = 0
        self.gaps = GapCounter()
        self.rates = RateMeter()
        self._started = time.monotonic()
        self._subs: list[zenoh.Subscriber] = []
        self._threads: list[threading.Thread] = []
        self._token: zenoh.LivelinessToken | None = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._q.append((str(sample.key_expr), sample.payload.to_bytes(), runtime_clock.receive_stamp(self.clock)))
        self._wake.set()

    def _writer(self) -> None:
        q = self._q
        while True:
            self._wake.wait(0.2)
            self._wake.clear()
            while q:
                key, payload, recv = q.popleft()
                rec = record_from_sample(key, payload, recv)
                self.gaps.see(key, rec.seq)
                self.sink.write(rec)
                self.received += 1
                self.bytes += len(payload)
            if self._done.is_set() and not q:
                return

    def health(self):
        return make_health(
            self.name, self._started, in_rates={"all": self.rates.rates().get("all", 0.0)},
            out_rates={}, counts={"received": self.received, "bytes": self.bytes, "seq_gaps": self.gaps.gaps,
                                  "queued": len(self._q)},
            latency_p50_ms=float("nan"), latency_p99_ms=float("nan"), last_error="", details=self.clock.details(),
        )

    def start(self) -> None:
        for k in self.keyexprs:
            self._subs.append(self.session.declare_subscriber(k, self._on_sample))
        self._threads = [threading.Thread(target=self._writer, name="mcap-writer", daemon=True),
                         HealthPublisher(self.session, self.name, self.health, self.stop_event)]
        for t in self._threads:
            t.start()
        self._token = self.session.liveliness().declare_token(keys.ALIVE.format(service=self.name))

    def stop(self) -> None:
        """Stop subscribing, drain what was received, finish the file."""
        self.stop_event.set()
        for s in self._subs:
            s.undeclare()
        self._done.set()
        self._wake.set()
        self._threads[0].join()
        self.sink.close()
        if self._token is not None:
            self._token.undeclare()
        log.info("recorded %d messages", self.received)
