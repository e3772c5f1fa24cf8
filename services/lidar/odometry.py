"""LiDAR odometry with kiss-icp on the motion-corrected non-ground points (already in body at each scan's
stamp, so kiss-icp's own deskewing is off). The planar part of kiss-icp's relative pose between consecutive
scans is the output, with a covariance that grows as fewer points register (kiss-icp gives none):
sigma = base * sqrt(ref_points / max(n, min_points)).

Single-threaded (max_num_threads = 1) so that a replay gives identical results.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OdometryParams:
    enabled: bool = True
    voxel_m: float = 0.5  # kiss-icp searches neighbouring voxels only: big enough for a scan's motion
    max_range_m: float = 40.0
    base_std_m: float = 0.02
    base_std_rad: float = 0.002
    ref_points: int = 500
    min_points: int = 20


@dataclass(frozen=True)
class OdometryStep:
    delta: np.ndarray  # dx, dy, dtheta in body at the previous scan
    cov: np.ndarray  # (3, 3)
    points: int


class KissOdometry:
    def __init__(self, params: OdometryParams | None = None) -> None:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        self.params = p = params or OdometryParams()
        cfg = KISSConfig()
        cfg.data.deskew = False
        cfg.data.max_range = p.max_range_m
        cfg.data.min_range = 0.0
        cfg.mapping.voxel_size = p.voxel_m
        cfg.registration.max_num_threads = 1
        self._icp = KissICP(cfg)
        self._last: np.ndarray | None = None

    def step(self, points: np.ndarray) -> OdometryStep | None:
        """Register one scan (N, 3); the relative motion since the previous one (None for the first or for a
        scan with fewer than min_points)."""
        p = self.params
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if len(pts) < p.min_points:
            return None
        _, source = self._icp.register_frame(pts, np.zeros(len(pts)))
        pose = np.array(self._icp.last_pose)
        prev, self._last = self._last, pose
        if prev is None:
            return None
        rel = np.linalg.inv(prev) @ pose
        delta = np.array([rel[0, 3], rel[1, 3], np.arctan2(rel[1, 0], rel[0, 0])])
        scale = np.sqrt(p.ref_points / max(len(source), p.min_points))
        cov = np.diag([(p.base_std_m * scale) ** 2] * 2 + [(p.base_std_rad * scale) ** 2])
        return OdometryStep(delta, cov, len(source))
