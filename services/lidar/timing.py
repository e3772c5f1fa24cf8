"""Sensor clock -> global time base for the Ouster's packet timestamps.

The OS1 stamps each column with its own clock (free running unless PTP-synced). `ClockMap` estimates the offset
global - sensor from pairs (packet receive stamp on the global base, newest sensor timestamp in the packet):
every pair gives an upper bound of the offset (the packet left after it was measured), so the estimate is the
minimum over a sliding window (default 2 s) minus a known minimum transport latency. A window, not the
all-time minimum, follows the sensor's drift (tens of ppm: 60 us over 2 s). Modes:

- "receive": the windowed minimum above (default; no configuration needed);
- "fixed": a configured offset and drift ([services.lidar.clock] offset_s / drift_ppm / ref_gps_s);
- "identity": the sensor already runs on the global base (PTP to GPS time).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

NS_PER_S = 1_000_000_000
CLOCK_MODES = ("receive", "fixed", "identity")


class ClockError(ValueError):
    """Bad clock-mapping parameters."""


@dataclass(frozen=True)
class ClockParams:
    mode: str = "receive"
    window_s: float = 2.0
    min_latency_ns: int = 0  # subtracted from the receive-time bound (the sensor's packet output delay)
    offset_ns: int = 0  # "fixed": sensor = global + offset + drift_ppm * 1e-6 * (global - ref_ns)
    drift_ppm: float = 0.0
    ref_ns: int = 0

    def __post_init__(self) -> None:
        if self.mode not in CLOCK_MODES:
            raise ClockError(f"clock mode {self.mode!r} not one of {', '.join(CLOCK_MODES)}")
        if not self.window_s > 0 or self.min_latency_ns < 0:
            raise ClockError("window_s must be > 0 and min_latency_ns >= 0")


class ClockMap:
    """Maps sensor timestamps (ns) to the global base. `observe` feeds receive pairs; `ready` once mapped."""

    def __init__(self, params: ClockParams | None = None) -> None:
        self.params = params or ClockParams()
        self._window_ns = int(self.params.window_s * NS_PER_S)
        self._mins: deque[tuple[int, int]] = deque()  # (receive stamp, offset), offsets increasing
        self.observations = 0

    @property
    def ready(self) -> bool:
        return self.params.mode != "receive" or bool(self._mins)

    @property
    def offset_ns(self) -> int:
        """Current estimate of global - sensor (at the newest observation for "receive")."""
        p = self.params
        if p.mode == "identity":
            return 0
        if p.mode == "fixed":
            return -p.offset_ns
        if not self._mins:
            raise ClockError("no clock observation yet")
        return self._mins[0][1] - p.min_latency_ns

    def observe(self, receive_global_ns: int, sensor_ns: int) -> None:
        """One pair: a packet received at receive_global_ns whose newest measurement is sensor_ns."""
        if sensor_ns <= 0:
            return
        self.observations += 1
        off = int(receive_global_ns) - int(sensor_ns)
        q = self._mins
        while q and q[-1][1] >= off:  # monotonic queue: the front is the window's minimum
            q.pop()
        q.append((int(receive_global_ns), off))
        while q and q[0][0] < receive_global_ns - self._window_ns:
            q.popleft()

    def to_global(self, sensor_ns: np.ndarray | int) -> np.ndarray:
        """int64 global ns; 0 stays 0 (a missing column)."""
        s = np.asarray(sensor_ns).astype(np.int64)
        p = self.params
        if p.mode == "fixed":
            rate = 1.0 + p.drift_ppm * 1e-6
            g = p.ref_ns + np.rint((s - p.offset_ns - p.ref_ns).astype(np.float64) / rate).astype(np.int64)
        else:
            g = s + self.offset_ns
        return np.where(s > 0, g, 0)
