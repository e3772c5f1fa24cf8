"""Geometry of the view: poses over time, body -> enu, covariance ellipses, the truth frame -> estimator enu."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from services.common.geodesy import EnuFrame


def wrap(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class PoseBuffer:
    """The last poses (x, y, theta) by stamp, to look up the pose at a scan's stamp (linear interpolation)."""

    def __init__(self, horizon_ns: int = 3_000_000_000, max_len: int = 4096) -> None:
        self.horizon_ns = horizon_ns
        self._buf: deque[tuple[int, float, float, float]] = deque(maxlen=max_len)

    def add(self, stamp: int, x: float, y: float, theta: float) -> None:
        if self._buf and stamp <= self._buf[-1][0]:
            return  # out of order or repeated: the buffer stays sorted
        self._buf.append((stamp, x, y, theta))
        while self._buf and self._buf[0][0] < stamp - self.horizon_ns:
            self._buf.popleft()

    @property
    def newest(self) -> int | None:
        return self._buf[-1][0] if self._buf else None

    def at(self, stamp: int) -> tuple[float, float, float] | None:
        """The pose at stamp, or None when stamp lies outside the buffered span."""
        b = self._buf
        if not b or stamp < b[0][0] or stamp > b[-1][0]:
            return None
        lo, hi = 0, len(b) - 1
        while hi - lo > 1:  # deque indexing is O(1) at the ends, O(n) in the middle; n is small
            mid = (lo + hi) // 2
            if b[mid][0] <= stamp:
                lo = mid
            else:
                hi = mid
        t0, x0, y0, a0 = b[lo]
        t1, x1, y1, a1 = b[hi]
        if stamp == t0:
            return x0, y0, a0
        if stamp == t1:
            return x1, y1, a1
        f = (stamp - t0) / (t1 - t0)
        return x0 + f * (x1 - x0), y0 + f * (y1 - y0), wrap(a0 + f * wrap(a1 - a0))


def body_to_enu(xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Points (n, 2+) in body at a pose -> enu; extra columns (z) pass through."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    out = np.array(xy, dtype=np.float64, copy=True)
    out[:, 0] = x + c * xy[:, 0] - s * xy[:, 1]
    out[:, 1] = y + s * xy[:, 0] + c * xy[:, 1]
    return out


def ellipse(center: np.ndarray, cov: np.ndarray, n_sigma: float = 3.0, n: int = 36) -> np.ndarray:
    """Closed polygon (n + 1, 2) of the n_sigma contour of a 2x2 covariance around center."""
    cov = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T)
    w, v = np.linalg.eigh(cov)
    radii = n_sigma * np.sqrt(np.clip(w, 0.0, None))
    t = np.linspace(0.0, 2.0 * np.pi, n + 1)
    unit = np.stack([np.cos(t) * radii[0], np.sin(t) * radii[1]], axis=1)
    return np.asarray(center, float)[:2] + unit @ v.T


class TruthAlignment:
    """2-D rigid map from the simulator's world frame (enu at its own origin) into the estimator's enu frame.

    Both are local tangent planes; their origins differ by metres at most, so the map is a rotation about up
    (tiny) plus a translation, fitted exactly through ECEF at the truth origin and one metre east and north.
    """

    def __init__(self, truth_origin: tuple[float, float, float], enu_ref: tuple[float, float, float]) -> None:
        src, dst = EnuFrame(*truth_origin), EnuFrame(*enu_ref)
        probe = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        mapped = dst.ecef_to_enu(src.enu_to_ecef(probe))
        self.offset = mapped[0, :2]
        self.matrix = np.stack([mapped[1, :2] - self.offset, mapped[2, :2] - self.offset], axis=1)
        self.yaw = math.atan2(self.matrix[1, 0], self.matrix[0, 0])

    def xy(self, pts: np.ndarray) -> np.ndarray:
        """Points (n, 2) in the truth frame -> (n, 2) in the estimator's enu."""
        return np.asarray(pts, float)[:, :2] @ self.matrix.T + self.offset

    def pose(self, pose: np.ndarray) -> tuple[float, float, float]:
        p = self.xy(np.asarray(pose[:2], float)[None])[0]
        return float(p[0]), float(p[1]), wrap(float(pose[2]) + self.yaw)
