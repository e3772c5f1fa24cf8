"""Motion correction: move each column's points into the body frame at the scan's reference stamp.

The vehicle's planar pose over the sweep comes from the common buffer of states (services.common.posebuffer:
the estimator's VehicleState or the simulator's TruthState), interpolated at each column's time; the lidar core
waits (services.runtime.align) until a state at or after the scan's newest column has arrived, so nothing is
extrapolated past the newest state. The relative transform of column time t to t_ref is T(t_ref)^-1 T(t), one
(cos, sin, tx, ty) per column.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common.angles import wrap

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
    dth = wrap(b[2] - a[2])
    return np.array([c * dx + s * dy, -s * dx + c * dy, dth])
