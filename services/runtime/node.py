"""The thin node shell: Zenoh in and out, health, liveliness, signals. All logic lives in the core.

Each subscription's zenoh FIFO is drained by a thread that only enqueues (key, payload, receive time), so
zenoh's network thread never waits for the GIL; one worker thread decodes, calls the core in arrival
order, and publishes what it returns. Sources (hardware readers of driver services) run in their own threads
and hand raw messages to the same queue, which are also published on their raw key.
Latched keys (schemas.keys.LATCHED, services/runtime/latch.py): the node keeps the last sample of each it
published or received and answers queries on it, and at start queries those among its core's inputs and hands
the replies to the core first, like samples, so a restarted service carries on without waiting for a publisher.

The node's clock (`services/runtime/clock.py`, the process's by default) sets the time base of the health
rates: per wall second, or with the simulated-time clock per simulated second (`sim_time` = 1 in the health
details, with the measured simulation rate; the counts are per wall second scaled by the simulated time that
passed in the same window), so that a simulator running at half real time does not show half the rates.
Latencies are wall time (the CPU's processing time).

Periodic work (`ServiceCore.tick_period_ns` > 0, the control's 10 ms cycle): a timer thread waits for each
period of the node's clock (simulated time too: it polls the clock, never sleeping past the next tick) and
queues a tick, which the worker runs between handles like an input. A timer that falls more than a period
behind skips the missed ticks (counted ``ticks_skipped``) rather than bursting: a cycle is about now.
"""

from __future__ import annotations

import logging
import math
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import zenoh

from schemas import Message, SchemaError, decode, encode, keys
from schemas.keys import Stream
from schemas.messages import Health
from services.runtime import clock as runtime_clock
from services.runtime.core import GapCounter, SeqStamper, ServiceCore
from services.runtime.health import HealthPublisher, make_health
from services.runtime.latch import Latch, fetch, wanted
from services.runtime.stats import LatencyWindow, RateMeter

log = logging.getLogger("fsd.node")

Emit = Callable[[str, Message], None]
Source = Callable[[Emit, threading.Event], None]
_STOP = object()
TICK_KEY = "<tick>"  # the queue's key of a periodic tick (payload: its time, ns)
RX_FIFO = 1 << 16  # samples per subscriber that zenoh holds while Python is busy


@runtime_checkable
class Sink(Protocol):
    """Where outputs of `stream` leave the service by hardware rather than Zenoh (the gateway's CAN writer). The
    worker hands each such output to `write` (True: written), counts `<name>.sent` / `<name>.send_failed`, then
    publishes it like any output, so the recording shows what went out. A builder returns sinks among its
    sources; the core stays pure (it returns the frame, the node writes it)."""

    stream: Stream
    name: str

    def write(self, key: str, msg: Message) -> bool: ...


class Node:
    """Runs one core on a Zenoh session until stop() (or SIGINT/SIGTERM with install_signals)."""

    def __init__(
        self,
        core: ServiceCore,
        session: zenoh.Session,
        sources: Sequence[Source | Sink] = (),
        name: str | None = None,
        health_period_s: float = 1.0,
        block: bool = True,
        clock: runtime_clock.Clock | None = None,
    ) -> None:
        self.core = core
        self.clock = clock or runtime_clock.current()
        self._sim_hist: deque[tuple[int, int]] = deque(maxlen=8)  # (monotonic, clock) at health reports
        self.name = name or core.name
        self.session = session
        self.sinks = [s for s in sources if isinstance(s, Sink)]
        self.sources = [s for s in sources if not isinstance(s, Sink)]
        self.health_period_s = health_period_s
        # BLOCK (the default): the car's own consumers (recorder, estimator) lose nothing; a laptop is served by
        # the router, which drops and downsamples towards it (schemas/keys.py PRIORITIES, deploy/zenoh/)
        self.congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self.stop_event = threading.Event()
        self._q: queue.Queue = queue.Queue(maxsize=100_000)
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._seq = SeqStamper()
        self._gaps = GapCounter()
        self._in = RateMeter()
        self._out = RateMeter()
        self._lat = LatencyWindow()
        # the CPU time (this thread's) of each handle that had outputs: the core's own cost, as the offline
        # pipeline measures it, unaffected by the queue or by other processes on the cores (health details)
        self._cpu = LatencyWindow()
        # a core is not thread-safe: the health thread reads its counts and details under this, between handles
        # (the estimator's details() runs its pending fusion work, which must not race the worker's)
        self._core_lock = threading.Lock()
        self._last_stamp: dict[str, int] = {}
        self._started = time.monotonic()
        self._threads: list[threading.Thread] = []
        self._subs: list[zenoh.Subscriber] = []
        self.latch = Latch(session)  # the last sample of each latched key seen, answered to queries
        self._token: zenoh.LivelinessToken | None = None
        self.failure: BaseException | None = None  # why a worker or source thread died (run_forever raises it)

    # --- plumbing -------------------------------------------------------------------------------------------
    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=self.congestion,
                                                 priority=getattr(zenoh.Priority, keys.priority_for(key)))
            self._pubs[key] = pub
        return pub

    def publish(self, key: str, msg: Message) -> None:
        self._seq.stamp(key, msg)
        try:
            payload = encode(msg, key)
        except SchemaError as e:  # a core produced an invalid message: count it, keep running
            self.core.counts["invalid_output"] += 1
            self.core.last_error = str(e)
            return
        self._publisher(key).put(payload)
        self.latch.keep(key, payload)
        self._out.tick(key)
        self.core.counts["published"] += 1

    def _receive(self, sub: zenoh.Subscriber) -> None:
        """Take samples from a subscriber's FIFO until it is undeclared."""
        for sample in sub.handler:
            self._on_sample(sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._q.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic_ns()))
        except queue.Full:
            self.core.counts["dropped_queue_full"] += 1

    def _emit_source(self, key: str, msg: Message, direct: bool = False) -> None:
        """Called by source threads: publish the raw message and queue it for the core. `direct`: publish it
        now, from the calling thread, and not to the core (the simulator's clock, which must leave before the
        emissions of its instant that the source writes next)."""
        if direct:
            self.publish(key, msg)
            return
        t = time.monotonic_ns()
        self._q.put((key, msg, t))

    def _worker(self) -> None:
        while True:
            item = self._q.get()
            if item is _STOP:
                return
            key, payload, t_recv = item
            if key is TICK_KEY:
                self._run_tick(payload, t_recv)
                continue
            self._in.tick(key)
            if isinstance(payload, Message):
                msg = payload
                self.publish(key, msg)
            else:
                try:
                    msg = decode(key, payload)
                except SchemaError as e:
                    self.core.counts["undecodable"] += 1
                    self.core.last_error = str(e)
                    continue
                self._gaps.see(key, msg.header.seq)
                self.latch.keep(key, payload)
            self.core.counts["received"] += 1
            if not isinstance(payload, Message):
                # out of stamp order on its key, as received. Not for the node's own sources: their header stamps
                # are the driver's best time at receive, which steps back once when its clock syncs (the DCU's
                # Unix clock 0.35 s off GPS time in the simulator: ~280 raw CAN frames "late" every run)
                last = self._last_stamp.get(key)
                if last is not None and msg.header.stamp < last:
                    self.core.counts["late"] += 1
                self._last_stamp[key] = max(msg.header.stamp, last or 0)
            with self._core_lock:
                c0 = time.thread_time_ns()
                outputs = self.core.handle_safely(key, msg)
                if outputs:
                    self._cpu.add((time.thread_time_ns() - c0) / 1e9)
            self._emit_outputs(outputs, t_recv)

    def _run_tick(self, now_ns: int, t_queued: int) -> None:
        with self._core_lock:
            outputs = self.core.tick_safely(now_ns)
        self.core.counts["ticks"] += 1
        self._emit_outputs(outputs, t_queued)

    def _emit_outputs(self, outputs: Sequence[tuple[str, Message]], t_in: int) -> None:
        """A core's outputs to the sinks and Zenoh; the latency from the input's (or tick's) queueing."""
        for okey, omsg in outputs:
            self._write_sinks(okey, omsg)
            self.publish(okey, omsg)
        if outputs:
            self._lat.add((time.monotonic_ns() - t_in) / 1e9)

    def _timer(self, period_ns: int, stop: threading.Event) -> None:
        """Queue a tick every period_ns of the node's clock (module doc); none before the clock has a time."""
        clock, next_ns = self.clock, 0
        while not stop.is_set():
            now = clock.now_ns()
            if now <= 0:
                stop.wait(0.001)
                continue
            if next_ns == 0:
                next_ns = now
            if now < next_ns:  # wall time until then is at most that (simulated time may run slower)
                stop.wait(min(max((next_ns - now) / 1e9, 0.001), period_ns / 1e9))
                continue
            self._q.put((TICK_KEY, now, time.monotonic_ns()))
            late = (now - next_ns) // period_ns
            if late:
                self.core.counts["ticks_skipped"] += int(late)
            next_ns += (late + 1) * period_ns

    def _write_sinks(self, key: str, msg: Message) -> None:
        for sink in self.sinks:
            if sink.stream.matches(key):
                ok = sink.write(key, msg)
                self.core.counts[f"{sink.name}.sent" if ok else f"{sink.name}.send_failed"] += 1

    def health(self) -> Health:
        p50, p99 = self._lat.percentiles_ms()
        with self._core_lock:
            counts = dict(self.core.counts)
            core_details = self.core.details()
        counts["seq_gaps"] = self._gaps.gaps
        counts["seq_repeats"] = self._gaps.repeats
        counts["seq_restarts"] = self._gaps.restarts  # publishers that restarted (not a problem in itself)
        scale = self._rate_scale()
        details = {**core_details, **self.clock.details()}
        cpu50, cpu99 = self._cpu.percentiles_ms()
        if math.isfinite(cpu50):
            details["handle_cpu.p50_ms"], details["handle_cpu.p99_ms"] = round(cpu50, 4), round(cpu99, 4)
        if self.clock.name != "wall":
            details["sim_time.real_time_factor"] = round(1.0 / scale, 4)  # simulated s per wall s, ~2 s
        return make_health(
            self.name,
            self._started,
            in_rates={k: v * scale for k, v in self._in.rates().items()},
            out_rates={k: v * scale for k, v in self._out.rates().items()},
            counts=counts,
            latency_p50_ms=p50,
            latency_p99_ms=p99,
            last_error=self.core.last_error[:1024],
            details=details,
        )

    def _rate_scale(self) -> float:
        """Wall seconds per second of the node's clock over the rate window (1 for the wall clock)."""
        if self.clock.name == "wall":
            return 1.0
        mono, now = time.monotonic_ns(), self.clock.now_ns()
        hist = self._sim_hist
        hist.append((mono, now))
        window = self._in.window_ns
        old = next(((m, c) for m, c in hist if m >= mono - window - window // 4), hist[0])
        d_sim = now - old[1]
        return (mono - old[0]) / d_sim if d_sim > 0 and old[1] > 0 else 1.0

    # --- lifecycle ------------------------------------------------------------------------------------------
    def start(self) -> None:
        self._token = self.session.liveliness().declare_token(keys.ALIVE.format(service=self.name))
        # latched inputs first (the sensor metadata, the ENU reference): a restarted service carries on with them
        for key, payload in fetch(self.session, wanted(self.core.inputs())):
            self._q.put((key, payload, time.monotonic_ns()))
        for pattern in self.core.inputs():
            # REMOTE only: what this node publishes (its sources' raw messages) it already handles itself. A FIFO,
            # not a callback: zenoh's network thread then never waits for the GIL, which under blocking congestion
            # control would hold back the router and every publisher behind it (recorder/live.py does the same)
            sub = self.session.declare_subscriber(pattern, zenoh.handlers.FifoChannel(RX_FIFO),
                                                  allowed_origin=zenoh.Locality.REMOTE)
            self._subs.append(sub)
            self._threads.append(threading.Thread(target=self._receive, args=(sub,), name=f"rx-{pattern}", daemon=True))
        self._threads.append(threading.Thread(target=self._fatal(self._worker), name=f"{self.name}-core", daemon=True))
        self._threads.append(
            HealthPublisher(self.session, self.name, self.health, self.stop_event, self.health_period_s)
        )
        if self.core.tick_period_ns > 0:
            self._threads.append(threading.Thread(target=self._fatal(self._timer),
                                                  args=(int(self.core.tick_period_ns), self.stop_event),
                                                  name=f"{self.name}-timer", daemon=True))
        for i, src in enumerate(self.sources):
            self._threads.append(
                threading.Thread(target=self._fatal(src), args=(self._emit_source, self.stop_event), name=f"src{i}",
                                 daemon=True)
            )
        for t in self._threads:
            t.start()
        log.info("%s up: inputs %s", self.name, self.core.inputs())

    def stop(self, timeout_s: float = 1.5) -> None:
        self.stop_event.set()
        for s in self._subs:
            s.undeclare()
        self._subs.clear()
        self._q.put(_STOP)
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        try:
            for okey, omsg in self.core.close():
                self.publish(okey, omsg)
        except Exception:
            log.exception("close failed")
        self.latch.close()
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def run_forever(self) -> None:
        """Start, wait for SIGINT/SIGTERM, stop: the process exits within 2 s of the signal. A worker or source
        thread that dies stops the node too, and its exception is raised here (`fsd service` exits non-zero)."""
        install_stop_signals(self.stop_event)
        self.start()
        while not self.stop_event.wait(0.2):
            pass
        self.stop()
        if self.failure is not None:
            raise self.failure

    def _fatal(self, target: Callable[..., None]) -> Callable[..., None]:
        """A thread target whose exception stops the node and is kept in `failure`: a service whose core or
        source thread died then exits non-zero (its supervisor restarts it) instead of idling on, alive."""
        def run(*args: object) -> None:
            try:
                target(*args)
            except BaseException as e:
                self.failure = self.failure or e
                log.error("%s: thread %s died: %s: %s", self.name, threading.current_thread().name,
                          type(e).__name__, e)
                self.stop_event.set()
        return run


def install_stop_signals(event: threading.Event) -> None:
    def handler(signum: int, _frame: object) -> None:
        event.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
