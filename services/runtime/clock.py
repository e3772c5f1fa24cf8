"""The runtime clock: what "now" is for receive stamps, on the global base (GPS ns); ROS's use_sim_time.

- `WallClock` ("wall"): the host's clock, `unix_to_gps_ns(time.time_ns())`. On the car, and for a simulator
  that keeps real time.
- `SimClock` ("sim"): the live simulator's time. The simulator publishes `fsd/clock` (`messages.Clock`,
  header.stamp = simulated GPS time) every `period_ns` of simulated time, right before the emissions of that
  instant. `now_ns()` is the newest clock value plus the wall time since it arrived times the measured
  simulation rate (simulated s per wall s: the median over the last clock intervals, so that one slow step of
  the simulator, a LiDAR sweep, does not slow the extrapolation of the others), never more than one period past
  the newest value, and never backwards: between two clock messages it neither stalls at a tick nor overtakes
  the simulator. 0 before the first clock message (no time yet). A clock that jumps back by more than
  `RESET_NS` (a new run, a replay from the start) starts a new timeline.

Same-machine fast path (`[runtime] clock_file`, set by `fsd run`): the simulator also writes each clock value,
with the monotonic time it wrote it, into a small shared file (`ClockFile`) before it sends that instant's
emissions; a SimClock reading it sees each tick before the data that follows it, and with its exact wall time.
Over Zenoh alone, a clock message crosses the router while the sensor's UDP packets go straight to the service:
on an overloaded machine the packets overtake the clock by tens of ms, every such receive stamp is early by
that, and the lidar's windowed-minimum clock estimation takes the earliest. With the file, Zenoh's clock
messages are ignored (the same values, later).

The mode is the car config's `[runtime] clock = "wall" | "sim"` (`mode_from_config`, validated on load);
`fsd run` sets it through $FSD_CONFIG_OVERRIDES. A process has one clock: the service shell installs it
(`install`) before the service is built, so a service's sources take `current()` when they are made; it
follows `fsd/clock` once the Zenoh session is open (`attach`). Tests pass their own clocks.
"""

from __future__ import annotations

import logging
import mmap
import os
import statistics
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Protocol

from services.common.timebase import NS_PER_S, gps_to_unix_ns, unix_to_gps_ns

log = logging.getLogger("fsd.clock")

MODES = ("wall", "sim")
CONFIG_KEY = "runtime.clock"
FILE_KEY = "runtime.clock_file"
DEFAULT_PERIOD_NS = 5_000_000  # the simulator's default clock period (5 ms of simulated time)
RESET_NS = NS_PER_S  # a clock message this far behind the newest one starts a new timeline
RATE_WINDOW = 15  # clock intervals in the rate's median
RATE_BOUNDS = (1e-3, 1e3)


class Clock(Protocol):
    name: str

    def now_ns(self) -> int:
        """Now on the global base (GPS ns); 0 when this clock has no time yet."""
        ...

    def details(self) -> dict[str, float]:
        """Health figures of the clock (which one, its rate)."""
        ...

    def attach(self, session: object) -> None:
        """Start following whatever it follows on this Zenoh session (nothing for the wall clock)."""
        ...


class WallClock:
    name = "wall"

    def now_ns(self) -> int:
        return unix_to_gps_ns(time.time_ns())

    def details(self) -> dict[str, float]:
        return {"sim_time": 0.0}

    def attach(self, session: object) -> None:
        pass


class SimClock:
    """Follows (simulated time, wall arrival time) pairs: pure logic in `update` / `now_ns` (both take an
    explicit wall time for tests; default `wall()`, the monotonic clock), the Zenoh part in `attach`."""

    name = "sim"

    def __init__(self, period_ns: int = DEFAULT_PERIOD_NS, wall: Callable[[], int] = time.monotonic_ns,
                 rate_window: int = RATE_WINDOW, file: str | os.PathLike | None = None) -> None:
        if period_ns <= 0:
            raise ValueError("period_ns must be positive")
        self.period_ns = int(period_ns)
        self._wall = wall
        self._lock = threading.Lock()
        self._sim = 0  # newest clock value
        self._at = 0  # the wall time it arrived
        self._last = 0  # newest value handed out (monotone)
        self._rates: deque[float] = deque(maxlen=rate_window)
        self.rate = 1.0  # measured simulated s per wall s
        self.ticks = 0
        self.stale = 0  # clock messages not newer than the newest (duplicates, reordering)
        self.resets = 0
        self._sub = None
        self._file = ClockFileReader(file) if file else None
        self._seen_file = 0  # the file's newest sequence number taken

    @property
    def ready(self) -> bool:
        return self.ticks > 0

    def update(self, sim_ns: int, wall_ns: int | None = None, period_ns: int | None = None) -> None:
        """A clock message with simulated time sim_ns arrived at wall time wall_ns."""
        wall_ns = self._wall() if wall_ns is None else int(wall_ns)
        with self._lock:
            self._update(int(sim_ns), wall_ns, period_ns)

    def _update(self, sim_ns: int, wall_ns: int, period_ns: int | None) -> None:
        """`update` under the lock."""
        if period_ns:
            self.period_ns = int(period_ns)
        if self.ticks and sim_ns <= self._sim:
            if sim_ns >= self._sim - RESET_NS:
                self.stale += 1
                return
            log.warning("simulated time jumped back %.3f s: new timeline", (self._sim - sim_ns) / 1e9)
            self.resets += 1
            self.ticks, self._last = 0, 0
            self._rates.clear()
        if self.ticks and wall_ns > self._at:
            r = (sim_ns - self._sim) / (wall_ns - self._at)
            self._rates.append(min(max(r, RATE_BOUNDS[0]), RATE_BOUNDS[1]))
            self.rate = statistics.median(self._rates)
        self._sim, self._at = sim_ns, wall_ns
        self.ticks += 1

    def poll_file(self, force: bool = False) -> bool:
        """Take the clock file's newest value, if it has a new one (True while the file is being written).
        `force`: try to open a file not open yet now rather than at the next retry."""
        f = self._file
        if f is None:
            return False
        if f.ok and f.newest_seq() == self._seen_file:
            return True  # nothing new (the common case: one 8-byte read)
        got = f.read(force)
        if got is None:
            return False
        seq, sim_ns, wall_ns, period_ns = got
        with self._lock:  # several receiver threads poll: one takes each value, none stamps before it has
            if seq != self._seen_file:
                self._seen_file = seq
                self._update(sim_ns, wall_ns, period_ns)
        return True

    @property
    def follows_file(self) -> bool:
        return self._file is not None and self._file.ok

    def now_ns(self, wall_ns: int | None = None) -> int:
        if self._file is not None:
            self.poll_file()
        wall_ns = self._wall() if wall_ns is None else int(wall_ns)
        with self._lock:
            if not self.ticks:
                return 0
            lead = min(int(max(0, wall_ns - self._at) * self.rate), self.period_ns)
            v = max(self._sim + lead, self._last)
            self._last = v
            return v

    @property
    def newest_ns(self) -> int:
        return self._sim

    def details(self) -> dict[str, float]:
        # step_rate: the extrapolation's rate (the median over clock intervals, not the average pace)
        return {"sim_time": 1.0, "sim_time.step_rate": round(self.rate, 4), "sim_time.ticks": float(self.ticks),
                "sim_time.resets": float(self.resets), "sim_time.file": float(self.follows_file)}

    def attach(self, session: object, key: str | None = None) -> None:
        """Follow the clock messages on `session` (a zenoh.Session). Undecodable ones are ignored."""
        from schemas import SchemaError, decode, keys

        key = key or keys.CLOCK.key()

        def on_sample(sample) -> None:
            t = self._wall()
            if self._file is not None and self.poll_file(force=True):
                return  # the file has the same values, earlier and with their exact times
            try:
                msg = decode(key, sample.payload.to_bytes())
            except SchemaError:
                return
            self.update(msg.header.stamp, t, msg.period_ns)

        # a FIFO drained by a thread, not a callback: zenoh's network thread must never wait for this process's
        # GIL, since that stalls every sample of the session (the node's inputs too) and, under blocking
        # congestion control, the router and the publishers behind it (services/runtime/node.py)
        import zenoh

        self._sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(1024))  # type: ignore[attr-defined]
        threading.Thread(target=_drain, args=(self._sub, on_sample), name="sim-clock", daemon=True).start()


def _drain(sub: object, on_sample: Callable[[object], None]) -> None:
    """Hand every sample of a FIFO subscriber to on_sample until it is undeclared."""
    for sample in sub.handler:  # type: ignore[attr-defined]
        on_sample(sample)


class ClockFile:
    """The simulator's side of the same-machine fast path: the newest clock value in a small shared file.

    Layout: the sequence number n of the newest complete value (u64; 0 = none yet), then two slots, n in slot
    n % 2: (n, simulated ns, monotonic ns when written, period ns, n). A writer preempted halfway through a
    value leaves the previous one readable (a single sequence lock would hide both from readers); a reader
    that races the writer on a slot sees the two copies of n differ and reads again."""

    _HEAD = struct.Struct("<Q")
    _SLOT = struct.Struct("<QqqQQ")
    SIZE = _HEAD.size + 2 * _SLOT.size

    def __init__(self, path: str | os.PathLike) -> None:
        # never truncated below SIZE while a reader may have it mapped (that would fault the reader)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if os.fstat(fd).st_size != self.SIZE:
                os.ftruncate(fd, self.SIZE)
            self._mm = mmap.mmap(fd, self.SIZE)
        finally:
            os.close(fd)
        self.seq = self._HEAD.unpack(self._mm[0:8])[0]  # a restarted simulator carries on

    def write(self, sim_ns: int, wall_ns: int, period_ns: int) -> None:
        n = self.seq + 1
        off = self._HEAD.size + (n % 2) * self._SLOT.size
        self._mm[off:off + self._SLOT.size] = self._SLOT.pack(n, sim_ns, wall_ns, period_ns, n)
        self._mm[0:8] = self._HEAD.pack(n)
        self.seq = n

    def close(self) -> None:
        self._mm.close()


class ClockFileReader:
    """Reads a `ClockFile` (opened when it appears, with the right size); None until it has a value."""

    def __init__(self, path: str | os.PathLike, retry_s: float = 0.05) -> None:
        self.path = os.fspath(path)
        self.retry_ns = int(retry_s * NS_PER_S)
        self._mm: mmap.mmap | None = None
        self._next_try = 0
        self.ok = False

    def _open(self, force: bool = False) -> mmap.mmap | None:
        now = time.monotonic_ns()
        if now < self._next_try and not force:
            return None
        self._next_try = now + self.retry_ns
        try:
            with open(self.path, "rb") as f:
                if os.fstat(f.fileno()).st_size < ClockFile.SIZE:
                    return None
                self._mm = mmap.mmap(f.fileno(), ClockFile.SIZE, access=mmap.ACCESS_READ)
        except OSError:
            return None
        return self._mm

    def newest_seq(self) -> int:
        """The sequence number of the newest complete value (0: none; the file must be open)."""
        return ClockFile._HEAD.unpack_from(self._mm, 0)[0] if self._mm is not None else 0

    def read(self, force: bool = False) -> tuple[int, int, int, int] | None:
        """(sequence, simulated ns, monotonic ns when written, period ns), or None (no file, no value yet)."""
        mm = self._mm or self._open(force)
        if mm is None:
            return None
        head, slot = ClockFile._HEAD, ClockFile._SLOT
        for _ in range(100):
            n = head.unpack_from(mm, 0)[0]
            if n == 0:
                return None
            s1, sim_ns, wall_ns, period_ns, s2 = slot.unpack_from(mm, head.size + (n % 2) * slot.size)
            if s1 == s2 == n:
                self.ok = True
                return n, sim_ns, wall_ns, period_ns
        return None


def receive_stamp(clock: Clock) -> int:
    """A receive stamp (GPS ns) from `clock`: the wall clock's while it has no time yet (before the simulator's
    first clock message; the simulator starts at the wall clock's time, so the two agree then)."""
    return clock.now_ns() or unix_to_gps_ns(time.time_ns())


def receive_times(clock: Clock) -> tuple[int, int]:
    """(receive stamp on the global base, the same as Unix ns for a RawPacket's rx_time_ns) from `clock`."""
    stamp = receive_stamp(clock)
    return stamp, max(0, gps_to_unix_ns(stamp))


def unix_seconds(clock: Clock) -> Callable[[], float]:
    """`clock` as a time.time()-like function (Unix seconds), for receivers that stamp in host time."""
    return lambda: gps_to_unix_ns(receive_stamp(clock)) / NS_PER_S


# --- the process's clock ------------------------------------------------------------------------------------

_current: Clock = WallClock()


def current() -> Clock:
    return _current


def install(clock: Clock) -> Clock:
    global _current
    _current = clock
    return clock


def make(mode: str, file: str | os.PathLike | None = None) -> Clock:
    if mode not in MODES:
        raise ValueError(f"clock mode must be one of {', '.join(MODES)}, got {mode!r}")
    return SimClock(file=file or None) if mode == "sim" else WallClock()


def mode_from_config(config) -> str:
    """[runtime] clock of the car config: "wall" (default) or "sim"."""
    from services.runtime.carconfig import ConfigError

    mode = config.get(CONFIG_KEY, str, "wall")
    if mode not in MODES:
        raise ConfigError(CONFIG_KEY, f"expected {' or '.join(MODES)}, got {mode!r}")
    return mode


def file_from_config(config) -> str:
    """[runtime] clock_file: the same-machine fast path of the simulated clock ("" = none)."""
    return config.get(FILE_KEY, str, "")


def from_config(config) -> Clock:
    return make(mode_from_config(config), file_from_config(config))
