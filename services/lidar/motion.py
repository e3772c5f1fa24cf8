"""Motion correction: move each column's points into the body frame at the scan's reference stamp.

The vehicle's planar pose over the sweep comes from a buffer of states (the estimator's VehicleState or the
simulator's TruthState): poses are interpolated linearly (yaw unwrapped) and extrapolated past the newest
state with its body twist (vx, vy, r), so a scan that ends a few ms after the last state still gets corrected.
The relative transform of column time t to t_ref is T(t_ref)^-1 T(t), one (cos, sin, tx, ty) per column.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

NS_PER_S = 1_000_000_000
MOTION_SOURCES = ("state", "truth", "none")


@dataclass(frozen=True)
class ColumnMotion:
    """Per-column planar transform into body at t_ref: p' = R(yaw) p + t. Arrays (W,)."""

    cos: np.ndarray
    sin: np.ndarray
    tx: np.ndarray
    ty: np.ndarray

    @classmethod
    def identity(cls, w: int) -> ColumnMotion:
        z = np.zeros(w)
        return cls(np.ones(w), z, z, z.copy())

    def apply(self, xyz: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Points (N, 3) of columns col (N,) -> corrected copy."""
        c, s = self.cos[col], self.sin[col]
        x, y = xyz[:, 0], xyz[:, 1]
        out = np.empty_like(xyz)
        out[:, 0] = c * x - s * y + self.tx[col]
        out[:, 1] = s * x + c * y + self.ty[col]
        out[:, 2] = xyz[:, 2]
        return out


class PoseBuffer:
    """Recent planar states (t_ns, x, y, yaw, vx, vy, r) in enu, in stamp order (late ones are dropped)."""

    def __init__(self, horizon_s: float = 1.0, max_gap_s: float = 0.3) -> None:
        self._buf: deque[tuple[float, ...]] = deque()
        self.horizon_ns = int(horizon_s * NS_PER_S)
        self.max_gap_ns = int(max_gap_s * NS_PER_S)
        self.dropped_late = 0

    def __len__(self) -> int:
        return len(self._buf)

    def add(self, t_ns: int, x: float, y: float, yaw: float, vx: float, vy: float, r: float) -> None:
        vals = (x, y, yaw, vx, vy, r)
        if not all(np.isfinite(vals)):
            raise ValueError("non-finite state")
        if self._buf and t_ns <= self._buf[-1][0]:
            self.dropped_late += 1
            return
        self._buf.append((float(t_ns), *vals))
        while self._buf and self._buf[0][0] < t_ns - self.horizon_ns:
            self._buf.popleft()

    def poses(self, times_ns: np.ndarray) -> np.ndarray | None:
        """(N, 3) x, y, yaw (unwrapped) at the times, or None if no state lies within max_gap of them."""
        if not self._buf:
            return None
        a = np.array(self._buf)
        t = np.asarray(times_ns, dtype=np.float64)
        if t.min() > a[-1, 0] + self.max_gap_ns or t.max() < a[0, 0] - self.max_gap_ns:
            return None
        yaw = np.unwrap(a[:, 3])
        out = np.column_stack([np.interp(t, a[:, 0], a[:, 1]), np.interp(t, a[:, 0], a[:, 2]),
                               np.interp(t, a[:, 0], yaw)])
        for end, mask in ((-1, t > a[-1, 0]), (0, t < a[0, 0])):
            if mask.any():  # constant twist beyond the buffer's ends
                _, x0, y0, _, vx, vy, r = a[end]
                dt = (t[mask] - a[end, 0]) / NS_PER_S
                th0 = yaw[end]
                th = th0 + r * dt
                mid = th0 + 0.5 * r * dt
                out[mask, 0] = x0 + (np.cos(mid) * vx - np.sin(mid) * vy) * dt
                out[mask, 1] = y0 + (np.sin(mid) * vx + np.cos(mid) * vy) * dt
                out[mask, 2] = th
        return out


def column_motion(poses: np.ndarray, ref_pose: np.ndarray) -> ColumnMotion:
    """Poses (W, 3) of the columns and the pose at t_ref -> the transforms T_ref^-1 T_col."""
    dth = poses[:, 2] - ref_pose[2]
    c0, s0 = np.cos(ref_pose[2]), np.sin(ref_pose[2])
    dx, dy = poses[:, 0] - ref_pose[0], poses[:, 1] - ref_pose[1]
    return ColumnMotion(np.cos(dth), np.sin(dth), c0 * dx + s0 * dy, -s0 * dx + c0 * dy)


def relative_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose b expressed in the frame of pose a (planar x, y, yaw)."""
    c, s = np.cos(a[2]), np.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    dth = (b[2] - a[2] + np.pi) % (2 * np.pi) - np.pi
    return np.array([c * dx + s * dy, -s * dx + c * dy, dth])
