"""The one time-indexed buffer of planar vehicle states: the pose at any stamp it covers.

Used by every consumer that needs the vehicle's pose at a measurement's stamp: LiDAR motion correction (the
pose of each column over the sweep), SLAM (the state at a scan), the viewer, the simulator's LiDAR model.
States (x, y, yaw in enu, body twist vx, vy, r, plus an optional payload such as the covariance) are kept in
stamp order over a horizon; a state not newer than the newest is refused (`add` returns False), so the
buffer never reorders. Inside the span poses are interpolated (linear in x, y; yaw along the shorter arc);
beyond its ends, up to `max_extrapolation_s`, they follow the end state's constant body twist (heading at
the interval's midpoint). Whether a consumer should wait for a state instead of extrapolating is the
business of `services.runtime.align`, which holds measurements until `covers` their stamp.

Two frames (REP 105's map and odom): `enu`, the states' own poses, which jump wherever the filter corrects
its position (every GNSS fix: decimetres with an uncorrected receiver); and `odom`, the same headings with
the position integrated from the body twist (trapezoidal between states), continuous and smooth but drifting.
A consumer that needs motion over a short span (LiDAR deskew over a sweep, SLAM odometry between keyframes)
takes `odom`; one that needs where the car is takes `enu`. Both start at the first state's pose.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from services.common.angles import lerp_angle, wrap

NS_PER_S = 1_000_000_000
_XY = {"enu": (0, 1), "odom": (6, 7)}  # the columns of a row holding each frame's position


class PoseAt(NamedTuple):
    pose: np.ndarray  # (3,) x, y, yaw (wrapped to [-pi, pi))
    extra: object  # the payload of the state at or after the stamp (the newest one when extrapolating)


class PoseBuffer:
    """Planar states by stamp (module doc). horizon_s: how far back states are kept behind the newest."""

    def __init__(self, horizon_s: float = 2.0, max_extrapolation_s: float = 0.0) -> None:
        self.horizon_ns = int(horizon_s * NS_PER_S)
        self.max_extrapolation_ns = int(max_extrapolation_s * NS_PER_S)
        self.stamps: list[int] = []
        self._rows: list[tuple[float, ...]] = []  # x, y, yaw, vx, vy, r, odom x, odom y
        self._extra: list[object] = []
        self.refused = 0  # states not newer than the newest

    def __len__(self) -> int:
        return len(self.stamps)

    @property
    def newest(self) -> int | None:
        return self.stamps[-1] if self.stamps else None

    @property
    def oldest(self) -> int | None:
        return self.stamps[0] if self.stamps else None

    def add(self, stamp: int, pose: Sequence[float], twist: Sequence[float] = (0.0, 0.0, 0.0),
            extra: object = None) -> bool:
        """Append a state; False (counted in `refused`) when it is not newer than the newest.

        ValueError for a non-finite pose or twist (the caller counts it as bad input)."""
        row = (float(pose[0]), float(pose[1]), float(pose[2]), float(twist[0]), float(twist[1]), float(twist[2]))
        if not all(math.isfinite(v) for v in row):
            raise ValueError(f"non-finite state at stamp {stamp}")
        stamp = int(stamp)
        if self.stamps and stamp <= self.stamps[-1]:
            self.refused += 1
            return False
        self.stamps.append(stamp)
        self._rows.append((*row, *self._odom_xy(stamp, row)))
        self._extra.append(extra)
        cut = bisect.bisect_left(self.stamps, stamp - self.horizon_ns)
        if cut > 0:
            del self.stamps[:cut], self._rows[:cut], self._extra[:cut]
        return True

    def truncate(self, stamp: int) -> None:
        """Drop every state at or after stamp (a consumer whose state time line jumped back: services/slam)."""
        keep = bisect.bisect_left(self.stamps, int(stamp))
        del self.stamps[keep:], self._rows[keep:], self._extra[keep:]

    def _odom_xy(self, stamp: int, row: tuple[float, ...]) -> tuple[float, float]:
        """The odom position of a new state: the previous one's plus the mean body velocity over the interval,
        turned by the mean heading (the first state, or one after a gap beyond the horizon: its enu position)."""
        if not self._rows or stamp - self.stamps[-2] > self.horizon_ns:
            return row[0], row[1]
        a = self._rows[-1]
        dt = (stamp - self.stamps[-2]) / NS_PER_S
        th = lerp_angle(a[2], row[2], 0.5)
        vx, vy = 0.5 * (a[3] + row[3]), 0.5 * (a[4] + row[4])
        c, s = math.cos(th), math.sin(th)
        return a[6] + (c * vx - s * vy) * dt, a[7] + (s * vx + c * vy) * dt

    def covers(self, stamp: int) -> bool:
        """True when stamp lies inside the buffered span (no extrapolation needed)."""
        return bool(self.stamps) and self.stamps[0] <= stamp <= self.stamps[-1]

    def at(self, stamp: int, frame: str = "enu") -> PoseAt | None:
        """The pose at stamp in `frame` (enu | odom; module doc) and the payload of the state at or after it;
        None outside span + extrapolation."""
        s = self.stamps
        if not s or stamp < s[0] - self.max_extrapolation_ns or stamp > s[-1] + self.max_extrapolation_ns:
            return None
        ix, iy = _XY[frame]
        i = bisect.bisect_left(s, stamp)
        if i < len(s) and s[i] == stamp:
            r = self._rows[i]
            return PoseAt(np.array([r[ix], r[iy], wrap(r[2])]), self._extra[i])
        if i == 0 or i == len(s):
            end = 0 if i == 0 else -1
            r = self._rows[end]
            p = _extrapolate((r[ix], r[iy], *r[2:6]), np.array([(stamp - s[end]) / NS_PER_S]))[0]
            p[2] = wrap(p[2])
            return PoseAt(p, self._extra[end])
        t0, t1 = s[i - 1], s[i]
        f = (stamp - t0) / (t1 - t0)
        a, b = self._rows[i - 1], self._rows[i]
        return PoseAt(np.array([a[ix] + f * (b[ix] - a[ix]), a[iy] + f * (b[iy] - a[iy]), lerp_angle(a[2], b[2], f)]),
                      self._extra[i])

    def poses(self, times_ns: np.ndarray, frame: str = "enu") -> np.ndarray | None:
        """(N, 3) x, y, yaw in `frame` at many times (yaw continuous over the buffer, not wrapped), or None when
        any time lies beyond the span plus the extrapolation limit."""
        s = self.stamps
        if not s:
            return None
        t = np.asarray(times_ns, dtype=np.float64)
        lo, hi = s[0] - self.max_extrapolation_ns, s[-1] + self.max_extrapolation_ns
        if len(t) and (t.min() < lo or t.max() > hi):
            return None
        ix, iy = _XY[frame]
        st = np.asarray(s, dtype=np.float64)
        a = np.asarray(self._rows)
        yaw = np.unwrap(a[:, 2])
        out = np.column_stack([np.interp(t, st, a[:, ix]), np.interp(t, st, a[:, iy]), np.interp(t, st, yaw)])
        for end, mask in ((-1, t > st[-1]), (0, t < st[0])):
            if mask.any():
                row = (a[end, ix], a[end, iy], yaw[end], *a[end, 3:6])
                out[mask] = _extrapolate(row, (t[mask] - st[end]) / NS_PER_S)
        return out


def _extrapolate(row: Sequence[float], dt: np.ndarray) -> np.ndarray:
    """Poses (N, 3) dt seconds from state row (x, y, yaw, vx, vy, r) at constant body twist."""
    x0, y0, th0, vx, vy, r = row
    mid = th0 + 0.5 * r * dt
    return np.column_stack([x0 + (np.cos(mid) * vx - np.sin(mid) * vy) * dt,
                            y0 + (np.sin(mid) * vx + np.cos(mid) * vy) * dt, th0 + r * dt])
