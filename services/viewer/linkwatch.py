"""What the live viewer says about its link (issue #19): on a pit-lane link the laptop's data may stop (a stall,
the link gone) or come thinned by the car's router (deploy/zenoh/router.json5 "downsampling"). Pure: fed the
arrival time of every sample and the estimator's health, it returns text logs on `/log/link` when the state
goes stale (none for STALE_S: the picture shows the last state, not the car now), when it is fresh again, and
when the state arrives at a lower rate than the estimator publishes (downsampled: so many of so many Hz).
"""

from __future__ import annotations

from collections import deque

import rerun as rr

from schemas import SchemaError, decode, keys
from services.viewer.scene import LogCall

STALE_S = 1.0  # no state for this long: stale
RATE_WINDOW_S = 2.0  # the state's arrival rate is counted over this window
DOWNSAMPLED_BELOW = 0.8  # received / published under this: downsampled
PATH = "/log/link"


class LinkWatch:
    def __init__(self, stale_s: float = STALE_S) -> None:
        self.stale_s = stale_s
        self.stale = False
        self.downsampled: bool | None = None
        self._last: tuple[int, int] | None = None  # (monotonic ns, stamp) of the newest state
        self._arrivals: deque[int] = deque()  # monotonic ns of the state's arrivals within RATE_WINDOW_S
        self._counting_since: int | None = None  # a rate is judged over a full window of fresh state only
        self._published_hz: float | None = None  # the estimator's own out rate of fsd/state (its health)

    def seen(self, key: str, payload: bytes, now_ns: int) -> None:
        if key == keys.STATE.key():
            try:
                stamp = decode(key, payload).header.stamp
            except SchemaError:
                return
            self._last = (now_ns, stamp)
            self._arrivals.append(now_ns)
            if self._counting_since is None:
                self._counting_since = now_ns
        elif key == keys.HEALTH.key(service="estimator"):
            try:
                rate = decode(key, payload).out_rates.get(keys.STATE.key())
            except SchemaError:
                return
            self._published_hz = float(rate) if rate else None

    def check(self, now_ns: int) -> list[LogCall]:
        """Text logs for what changed since the last check (called a few times a second)."""
        if self._last is None:
            return []
        t_last, stamp = self._last
        age_s = (now_ns - t_last) / 1e9
        here = stamp + (now_ns - t_last)  # on the stamp timeline: where "now" would be
        out: list[LogCall] = []
        if age_s > self.stale_s and not self.stale:
            self.stale = True
            out.append(_log(f"stale: no state for {age_s:.1f} s (link stalled or down); showing the last one",
                            rr.TextLogLevel.WARN, here))
        elif age_s <= self.stale_s and self.stale:
            self.stale = False
            self._arrivals.clear()  # the rate starts again from the link's return
            self._counting_since = t_last
            self._arrivals.append(t_last)
            out.append(_log("live again: newest state shown", rr.TextLogLevel.INFO, stamp))
        out += self._check_rate(now_ns, stamp)
        return out

    def _check_rate(self, now_ns: int, stamp: int) -> list[LogCall]:
        while self._arrivals and self._arrivals[0] < now_ns - RATE_WINDOW_S * 1e9:
            self._arrivals.popleft()
        full = self._counting_since is not None and now_ns - self._counting_since >= RATE_WINDOW_S * 1e9
        if self.stale or not self._published_hz or not full:
            return []
        got_hz = len(self._arrivals) / RATE_WINDOW_S
        down = got_hz < DOWNSAMPLED_BELOW * self._published_hz
        was, self.downsampled = self.downsampled, down
        if down and not was:
            return [_log(f"downsampled: state at {got_hz:.0f} Hz of the car's {self._published_hz:.0f} Hz",
                         rr.TextLogLevel.INFO, stamp)]
        if was and not down:
            return [_log("full rate: every state arrives", rr.TextLogLevel.INFO, stamp)]
        return []


def _log(text: str, level: str, stamp: int) -> LogCall:
    return LogCall(PATH, rr.TextLog(text, level=level), stamp)
