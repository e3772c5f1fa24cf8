"""Rates, counters and latency percentiles for service health."""

from __future__ import annotations

import math
import time
from collections import Counter, deque

import numpy as np


class RateMeter:
    """Events per second per name over a sliding window (monotonic clock)."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_ns = int(window_s * 1e9)
        self._events: dict[str, deque[int]] = {}

    def tick(self, name: str, now_ns: int | None = None) -> None:
        now = time.monotonic_ns() if now_ns is None else now_ns
        self._events.setdefault(name, deque()).append(now)

    def rates(self, now_ns: int | None = None) -> dict[str, float]:
        now = time.monotonic_ns() if now_ns is None else now_ns
        out: dict[str, float] = {}
        for name, q in self._events.items():
            while q and q[0] < now - self.window_ns:
                q.popleft()
            out[name] = len(q) * 1e9 / self.window_ns
        return out


class LatencyWindow:
    """The last N processing latencies, for p50/p99."""

    def __init__(self, size: int = 4096) -> None:
        self._q: deque[float] = deque(maxlen=size)

    def add(self, seconds: float) -> None:
        self._q.append(seconds)

    def percentiles_ms(self) -> tuple[float, float]:
        if not self._q:
            return math.nan, math.nan
        a = np.fromiter(self._q, float) * 1e3
        p50, p99 = np.percentile(a, [50, 99])
        return float(p50), float(p99)


class Counts(Counter):
    """Named event counts (received, published, rejected, late, undecodable, ...)."""
