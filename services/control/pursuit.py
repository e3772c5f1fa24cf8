"""Path following from the live state: pure pursuit (lateral) and speed-profile tracking (longitudinal).

Pure pursuit steers the rear axle onto a circle through a point `lookahead` ahead on the path (Coulter 1992):
delta = atan(2 L sin(alpha) / l_d), the look-ahead growing with speed. The speed loop tracks the profile read a
little ahead (the actuators' lag) with a proportional term on top of the profile's own acceleration, and asks
for an acceleration, which `actuation.py` turns into DV_* requests. Pure: the state and path in, a request out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class FollowerParams:
    wheelbase: float = 1.53  # [m] (the car's, config [services.control])
    cog_to_rear: float = 1.26  # [m] from the body origin (the state's point, the IMU) back to the rear axle
    lookahead_min: float = 2.0  # [m]
    lookahead_time: float = 0.10  # [s] look-ahead per m/s (0.15: xte 0.24-0.27 m, the car cut the corners)
    lookahead_max: float = 9.0
    speed_gain: float = 2.0  # [1/s]
    preview_s: float = 0.2  # profile read this far ahead
    steer_max: float = 0.45  # [rad]


@dataclass(frozen=True, slots=True)
class Request:
    steer: float  # road-wheel angle [rad], positive left
    accel: float  # longitudinal acceleration asked for [m/s^2] (negative: brake)
    index: int  # nearest path point
    cross_track: float  # [m], positive: the car is left of the path
    v_ref: float  # [m/s]


class PathFollower:
    """Follows one path (xy, speed) at a time; `set_path` replaces it (a replan) and keeps nothing else."""

    def __init__(self, params: FollowerParams | None = None) -> None:
        self.p = params or FollowerParams()
        self.xy = np.zeros((0, 2))
        self.speed = np.zeros(0)
        self.closed = False

    def set_path(self, xy: np.ndarray, speed: np.ndarray, closed: bool) -> None:
        self.xy, self.speed, self.closed = np.asarray(xy, float), np.asarray(speed, float), bool(closed)
        self._s = _arc_length(self.xy, self.closed)

    def _nearest(self, x: float, y: float) -> int:
        return int(np.argmin(np.hypot(self.xy[:, 0] - x, self.xy[:, 1] - y)))

    def _ahead(self, i: int, distance: float) -> int:
        """The path index `distance` metres of arc after i (wrapping on a closed path, clamped on an open one)."""
        s, n = self._s, len(self.xy)
        target = s[i] + distance
        if self.closed:
            total = s[-1] + float(np.hypot(*(self.xy[0] - self.xy[-1])))
            target %= total
        return min(int(np.searchsorted(s, target)), n - 1)

    def request(self, x: float, y: float, yaw: float, vx: float) -> Request | None:
        """None without a path (the caller brakes)."""
        if len(self.xy) < 2:
            return None
        p = self.p
        c, s = math.cos(yaw), math.sin(yaw)
        rx, ry = x - c * p.cog_to_rear, y - s * p.cog_to_rear
        i = self._nearest(x, y)
        ld = min(p.lookahead_max, max(p.lookahead_min, p.lookahead_min + p.lookahead_time * max(vx, 0.0)))
        j = self._ahead(i, ld)
        dx, dy = self.xy[j, 0] - rx, self.xy[j, 1] - ry
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        steer = math.atan2(2.0 * p.wheelbase * ly, max(lx * lx + ly * ly, 1e-6))
        steer = max(-p.steer_max, min(p.steer_max, steer))
        k = self._ahead(i, max(vx, 0.0) * p.preview_s)
        v_ref = float(self.speed[k])
        a_profile = _profile_accel(self.speed, self._s, k)
        accel = a_profile + p.speed_gain * (v_ref - vx)
        nxt = self.xy[min(i + 1, len(self.xy) - 1)] if i + 1 < len(self.xy) or not self.closed else self.xy[0]
        prv = self.xy[i] if not np.allclose(nxt, self.xy[i]) else self.xy[max(i - 1, 0)]
        t = nxt - prv
        t = t / max(float(np.hypot(*t)), 1e-9)
        e = float(-(x - self.xy[i, 0]) * t[1] + (y - self.xy[i, 1]) * t[0])
        return Request(steer, accel, i, e, v_ref)


def _arc_length(xy: np.ndarray, closed: bool) -> np.ndarray:
    if len(xy) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])


def _profile_accel(speed: np.ndarray, s: np.ndarray, k: int) -> float:
    """dv/dt = v dv/ds of the profile at k (forward difference)."""
    if k + 1 >= len(speed):
        return 0.0
    ds = s[k + 1] - s[k]
    if ds <= 1e-9:
        return 0.0
    return float((speed[k + 1] ** 2 - speed[k] ** 2) / (2.0 * ds))
