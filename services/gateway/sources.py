"""The gateway's hardware side: one `CanPort` per configured bus (python-can Bus API: socketcan, virtual, the
project's fsdloop) that reads frames as a node Source and writes command frames, and `LogFileSource` (a
candump .log / ASC / BLF file replayed as if received).

Frames are emitted as CanFrame on ``fsd/raw/can/<bus>`` with rx_time_ns = the frame's receive timestamp (ns; when
the interface gives none, now on the runtime clock of services/runtime/clock.py as Unix ns: the host clock, or
the simulator's time with [runtime] clock = "sim") and header.stamp = ``stamp_of(rx_time_ns)`` (the core's best
global estimate, 0 before one exists). Bus
errors never stop a source: error frames, receive/send errors, BusState ERROR/PASSIVE and reconnects are
counted in a `BusStatus` whose snapshot the core merges into health ``details``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import can

from schemas import Header, Message, keys
from schemas.messages import CanFrame
from services.gateway.canlog import CanLogError, bus_name, open_log
from services.runtime import clock as runtime_clock
from services.runtime.node import Emit

log = logging.getLogger("fsd.gateway")

StampOf = Callable[[int], int]
BusFactory = Callable[..., can.BusABC]
STATE_CODES = {can.BusState.ACTIVE: 0.0, can.BusState.PASSIVE: 1.0, can.BusState.ERROR: 2.0}
DISCONNECTED = -1.0
IO_ERRORS = (can.CanError, OSError, ValueError)


class BusStatus:
    """Thread-safe counters of one bus: frames, error_frames, remote_frames, recv_errors, send_errors, sent,
    connect_errors, reconnects, passive, bus_off; plus the state (0 active, 1 passive, 2 error/bus-off,
    -1 disconnected)."""

    def __init__(self, bus: str) -> None:
        self.bus = bus
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self.state = DISCONNECTED
        self.last_error = ""

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n

    def error(self, name: str, exc: BaseException) -> None:
        self.add(name)
        self.last_error = f"{name}: {exc}"

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            out = {f"bus.{self.bus}.{k}": float(v) for k, v in self._counts.items()}
        out[f"bus.{self.bus}.state"] = self.state
        return out


def merged_health(statuses: Mapping[str, BusStatus]) -> Callable[[], dict[str, float]]:
    def snapshot() -> dict[str, float]:
        out: dict[str, float] = {}
        for s in statuses.values():
            out.update(s.snapshot())
        return out

    return snapshot


def to_frame(msg: can.Message, bus: str, stamp_of: StampOf | None, live: bool = True,
             clock: runtime_clock.Clock | None = None) -> CanFrame:
    """A python-can message -> CanFrame; rx_time_ns from msg.timestamp (float s near 1.7e9 resolves ~0.24 us, so
    it is rounded to the microsecond, candump's resolution), or (live) now on `clock` (default the process's)
    as Unix ns if the interface gave none."""
    if msg.timestamp > 0 or not live:
        rx = round(msg.timestamp * 1e6) * 1000
    else:
        rx = runtime_clock.receive_times(clock or runtime_clock.current())[1]
    data = bytes(msg.data)
    return CanFrame(
        header=Header(stamp_of(rx) if stamp_of else 0, 0, ""),
        bus=bus,
        arbitration_id=msg.arbitration_id,
        is_extended=bool(msg.is_extended_id),
        is_fd=bool(msg.is_fd),
        dlc=len(data),
        data=data,
        rx_time_ns=rx,
    )


class CanPort:
    """One bus: ``port(emit, stop)`` is its read loop (a node Source, reconnecting with backoff), ``send(frame)``
    its thread-safe writer (False when the bus is down or the send failed; both counted)."""

    def __init__(
        self,
        bus: str,
        interface: str,
        channel: str,
        options: Mapping[str, Any] | None = None,
        *,
        stamp_of: StampOf | None = None,
        factory: BusFactory = can.Bus,
        backoff_s: tuple[float, float] = (0.2, 5.0),
        poll_s: float = 0.1,
        state_period_s: float = 1.0,
        clock: runtime_clock.Clock | None = None,
    ) -> None:
        self.bus, self.interface, self.channel = bus, interface, channel
        self.clock = clock or runtime_clock.current()
        self.options = dict(options or {})
        if interface == "fsdloop" and self.clock.name != "wall":
            # the loopback bus stamps frames without preserved stamps on receipt: in the runtime clock's time
            self.options.setdefault("clock", runtime_clock.unix_seconds(self.clock))
        self.stamp_of = stamp_of
        self.status = BusStatus(bus)
        self._factory = factory
        self._backoff = backoff_s
        self._poll_s = poll_s
        self._state_period_s = state_period_s
        self._lock = threading.Lock()
        self._bus: can.BusABC | None = None
        self._opened = 0
        self.key = keys.RAW_CAN.key(bus)

    def _open(self) -> can.BusABC:
        bus = self._factory(interface=self.interface, channel=self.channel, **self.options)
        with self._lock:
            self._bus = bus
        self.status.state = 0.0
        self._opened += 1
        if self._opened > 1:
            self.status.add("reconnects")
        log.info("bus %s up (%s %s)", self.bus, self.interface, self.channel)
        return bus

    def _close(self) -> None:
        with self._lock:
            bus, self._bus = self._bus, None
            if bus is not None:
                try:
                    bus.shutdown()
                except IO_ERRORS:
                    pass
        self.status.state = DISCONNECTED

    def _poll_state(self, bus: can.BusABC) -> None:
        try:
            state = bus.state
        except (NotImplementedError, *IO_ERRORS):
            return
        code = STATE_CODES.get(state, 0.0)
        if code != self.status.state:
            if state == can.BusState.ERROR:
                self.status.add("bus_off")
                log.warning("bus %s: error state (bus-off)", self.bus)
            elif state == can.BusState.PASSIVE:
                self.status.add("passive")
        self.status.state = code

    def __call__(self, emit: Emit, stop: threading.Event) -> None:
        delay = self._backoff[0]
        next_state = 0.0
        try:
            while not stop.is_set():
                bus = self._bus
                if bus is None:
                    try:
                        bus = self._open()
                        delay = self._backoff[0]
                    except IO_ERRORS as exc:
                        self.status.error("connect_errors", exc)
                        stop.wait(delay)
                        delay = min(2 * delay, self._backoff[1])
                        continue
                try:
                    msg = bus.recv(self._poll_s)
                except IO_ERRORS as exc:
                    self.status.error("recv_errors", exc)
                    log.warning("bus %s: receive failed (%s); reconnecting", self.bus, exc)
                    self._close()
                    continue
                now = time.monotonic()
                if now >= next_state:
                    self._poll_state(bus)
                    next_state = now + self._state_period_s
                if msg is None:
                    continue
                if msg.is_error_frame:
                    self.status.add("error_frames")
                    continue
                if msg.is_remote_frame:
                    self.status.add("remote_frames")
                    continue
                self.status.add("frames")
                emit(self.key, to_frame(msg, self.bus, self.stamp_of, clock=self.clock))
        finally:
            self._close()

    def send(self, frame: CanFrame) -> bool:
        msg = can.Message(arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended, is_fd=frame.is_fd,
                          data=frame.data)
        with self._lock:
            bus = self._bus
            if bus is None:
                self.status.add("send_errors")
                self.status.last_error = "send_errors: bus not connected"
                return False
            try:
                bus.send(msg, timeout=0.05)
            except IO_ERRORS as exc:
                self.status.error("send_errors", exc)
                return False
        self.status.add("sent")
        return True


class BusWriters:
    """The node's Sink for the core's CAN_TX outputs: each frame goes to the port of its bus (counted by the node
    as command.sent / command.send_failed, by the port as bus.<bus>.sent / send_errors)."""

    stream = keys.CAN_TX
    name = "command"

    def __init__(self, ports: Mapping[str, CanPort]) -> None:
        self.ports = dict(ports)

    def write(self, key: str, msg: Message) -> bool:
        port = self.ports.get(msg.bus) if isinstance(msg, CanFrame) else None
        return port.send(msg) if port is not None else False


class LogFileSource:
    """Replays a CAN log file as received frames (rx_time_ns = the log's timestamps) on the mapped buses.

    ``bus_of_channel`` maps log channels to bus names (as `canlog.bus_name`); frames of other channels are
    counted ``unknown_channel``. ``speed`` 1.0 keeps the log's timing, 0 replays as fast as possible.
    """

    def __init__(
        self,
        path: str | Path,
        buses: set[str] | frozenset[str],
        bus_of_channel: Mapping[str, str] | None = None,
        *,
        stamp_of: StampOf | None = None,
        speed: float = 1.0,
    ) -> None:
        self.path = Path(path)
        self.buses = frozenset(buses)
        self.channel_map = {str(k): v for k, v in (bus_of_channel or {}).items()}
        self.stamp_of = stamp_of
        self.speed = speed
        self.status = BusStatus("log")
        self.done = threading.Event()

    def __call__(self, emit: Emit, stop: threading.Event) -> None:
        try:
            reader = open_log(self.path)
        except CanLogError as exc:
            self.status.error("open_errors", exc)
            log.error("%s", exc)
            self.done.set()
            return
        t_log0: float | None = None
        t_wall0 = time.monotonic()
        try:
            for msg in reader:
                if stop.is_set():
                    break
                if self.speed > 0:
                    t_log0 = msg.timestamp if t_log0 is None else t_log0
                    wait = t_wall0 + (msg.timestamp - t_log0) / self.speed - time.monotonic()
                    if wait > 0 and stop.wait(wait):
                        break
                if msg.is_error_frame or msg.is_remote_frame:
                    self.status.add("error_frames" if msg.is_error_frame else "remote_frames")
                    continue
                bus = bus_name(msg.channel, self.channel_map)
                if bus not in self.buses:
                    self.status.add("unknown_channel")
                    continue
                self.status.add("frames")
                emit(keys.RAW_CAN.key(bus), to_frame(msg, bus, self.stamp_of, live=False))
        except (ValueError, OSError, EOFError, KeyError) as exc:  # a truncated or corrupt file
            self.status.error("read_errors", exc)
            log.error("%s: corrupt log: %s", self.path, exc)
        finally:
            stop_reader = getattr(reader, "stop", None)
            if stop_reader is not None:
                stop_reader()
            self.done.set()
