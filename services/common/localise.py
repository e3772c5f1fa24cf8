"""Where the car is on the SLAM map now: SLAM's last pose carried forward by the estimator's odometry since
(REP 105: map -> odom -> body). The estimator's enu position follows GNSS, whose error wanders metres against a
map built from LiDAR cones; SLAM's pose is on the map but comes at the scan rate and late; the estimator's odom
(services/common/posebuffer.py) is smooth and current. Before SLAM has a pose, the estimator's enu pose."""

from __future__ import annotations

import math

import numpy as np

from services.common.posebuffer import PoseBuffer


class MapLocaliser:
    def __init__(self, horizon_s: float = 3.0, max_extrapolation_s: float = 0.25) -> None:
        self.states = PoseBuffer(horizon_s=horizon_s, max_extrapolation_s=max_extrapolation_s)
        self._slam: tuple[int, np.ndarray] | None = None

    def add_state(self, stamp: int, x: np.ndarray) -> None:
        """An estimator state (x = p_x, p_y, theta, v_x, v_y, r); an older or repeated one is ignored."""
        if self.states.newest is None or stamp > self.states.newest:
            self.states.add(stamp, x[:3], x[3:6])

    def add_slam_pose(self, stamp: int, pose: np.ndarray) -> None:
        self._slam = (stamp, np.asarray(pose, float))

    def pose_at(self, t_ns: int) -> np.ndarray | None:
        """(x, y, yaw) on the map at t_ns; None without a state covering it (within the extrapolation)."""
        odom_now = self.states.at(t_ns, "odom")
        if odom_now is None:
            return None
        odom_then = self.states.at(self._slam[0], "odom") if self._slam is not None else None
        if odom_then is None:
            enu = self.states.at(t_ns, "enu")
            return None if enu is None else enu.pose
        base = self._slam[1]  # type: ignore[index]
        rel = relative(odom_then.pose, odom_now.pose)
        c, s = math.cos(base[2]), math.sin(base[2])
        return np.array([base[0] + c * rel[0] - s * rel[1], base[1] + s * rel[0] + c * rel[1], base[2] + rel[2]])


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose b in the frame of pose a (x, y, yaw)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, b[2] - a[2]])
