"""SLAM's pose into the estimator: the map -> enu transform, and when a SLAM pose may be fused.

Frames. SLAM builds its map in enu as the estimator had it while mapping (services/slam/core.py: the chain
starts at the estimator's pose, its odometry is the estimator's twist): the map sits off the estimator's
current enu by the estimator's error then (centimetres with RTK, metres with an uncorrected receiver, whose
shared error wanders) plus the mapping drift. So the pose is carried into enu by a rigid transform (rotation
delta, translation t) learnt from pairs (SLAM pose, the estimator's state at its stamp): delta the running mean
of the heading differences over `slam_frame_tau_s`, t of the position differences after that rotation over
`slam_offset_tau_s` (exponential means; MapFrame.learn says why the two differ).

Counting nothing twice. SLAM's localiser starts from the estimator's state (its pose at the first scan, the
mapper's at the freeze) and predicts every scan with the estimator's odometry; its map was anchored by the
estimator's GNSS-aided states. So:
- while GNSS is fused (the state not dead reckoning), the SLAM pose holds nothing the estimator lacks but the
  cones, and those only relative to a map whose anchor is the estimator's own GNSS: it is not fused, it only
  teaches the transform;
- while GNSS is lost (no fix fused for `dead_reckoning_s`), the transform is frozen and the pose is fused: the
  cones against the map then bound the drift, which is the information dead reckoning lacks. The transform's
  own error is the estimator's error when GNSS left, so its covariance then (P of position and heading at the
  last pair learnt, p0) bounds what the poses may teach: R grows so that the pose covariance after each update
  stays >= p0 (MapFrame.common_r), since every fused pose shares that one error; the fused poses bound the drift
  since GNSS left, never the error the estimator had then;
- the localiser is a filter, each pose carries the previous ones (its prior) and the odometry the estimator
  gave it: R of each is scaled by 1 + 2 tau / interval (`slam_pose_tau_s`), so that a window of tau counts as
  one pose, as the wheels' slip and the Correvit's systematic errors are counted (measurements.py).
Only poses SLAM stamps as on a frozen map (header.frame FROZEN_MAP_FRAME) are used: in mapping mode the pose
is the estimator's own pose refined by a map still being made from it.
"""

from __future__ import annotations

import math

import numpy as np

from services.common.angles import wrap


class MapFrame:
    """The map -> enu transform (learn) and SLAM poses carried through it (to_enu)."""

    def __init__(self, tau_s: float, offset_tau_s: float, min_s: float) -> None:
        self._tau, self._offset_tau, self._min = tau_s, offset_tau_s, min_s
        self._w = self._w_offset = 0.0  # the exponential weights of the pairs learnt (s of poses)
        self._seen_s = 0.0  # and how long they span, without the decay
        self._sin = self._cos = 0.0
        self._map = np.zeros(2)  # recent means of the pairs' positions (map, enu), about _ref
        self._enu = np.zeros(2)
        self._ref: np.ndarray | None = None
        self._last: int | None = None
        self.p0 = np.zeros((3, 3))  # the estimator's P (position, heading) at the last pair: the transform's error

    @property
    def ready(self) -> bool:
        return self._seen_s >= self._min - 1e-9

    def learn(self, stamp: int, pose: np.ndarray, x: np.ndarray, p: np.ndarray) -> None:
        """One pair: SLAM's pose on its map, the estimator's state x (its P) at the same stamp, GNSS fused. The
        rotation is a mean over tau_s (the map's, fixed); the translation over offset_tau_s: the estimate follows
        the receiver's shared error, which wanders, and the fused pose must carry on from where the estimate was
        when GNSS left, not from where it was on average."""
        dt = 0.0 if self._last is None else min(max((stamp - self._last) * 1e-9, 0.0), 1.0)
        self._last = stamp
        if self._ref is None:
            self._ref = np.array(pose[:2], dtype=float)
        self._w = self._w * math.exp(-dt / self._tau) + dt  # each pair weighs its interval: a mean over time
        self._w_offset = self._w_offset * math.exp(-dt / self._offset_tau) + dt
        k = dt / self._w if self._w > 0.0 else 1.0
        ko = dt / self._w_offset if self._w_offset > 0.0 else 1.0
        d = float(wrap(x[2] - pose[2]))
        self._sin += k * (math.sin(d) - self._sin)
        self._cos += k * (math.cos(d) - self._cos)
        self._map += ko * (np.asarray(pose[:2], float) - self._ref - self._map)
        self._enu += ko * (np.asarray(x[:2], float) - self._ref - self._enu)
        self._seen_s += dt
        self.p0 = np.asarray(p, float)[:3, :3].copy()

    def transform(self) -> tuple[float, np.ndarray]:
        """(delta, t): enu = R(delta) map + t."""
        assert self._ref is not None
        delta = math.atan2(self._sin, self._cos)
        c, s = math.cos(delta), math.sin(delta)
        rot = np.array([[c, -s], [s, c]])
        return delta, self._ref + self._enu - rot @ (self._ref + self._map)

    def to_enu(self, pose: np.ndarray, cov: np.ndarray) -> tuple[tuple[float, float, float], np.ndarray]:
        """The pose in enu and SLAM's covariance turned into enu (the transform's error: common_r)."""
        delta, t = self.transform()
        c, s = math.cos(delta), math.sin(delta)
        rot = np.eye(3)
        rot[:2, :2] = [[c, -s], [s, c]]
        p = rot[:2, :2] @ np.asarray(pose[:2], float) + t
        r = rot @ np.asarray(cov, float) @ rot.T
        return (float(p[0]), float(p[1]), float(wrap(pose[2] + delta))), 0.5 * (r + r.T)

    def common_r(self, p_pose: np.ndarray) -> np.ndarray:
        """What R must add so that the update leaves the estimator's pose covariance (now p_pose) no smaller than
        p0: (p0^-1 - p_pose^-1)^-1, infinite along what p_pose does not exceed p0 in. Every fused pose shares the
        transform's error: counted as independent, a few hundred of them would shrink P far below it (module doc)."""
        a = np.linalg.inv(self.p0) - np.linalg.inv(p_pose)
        lam, v = np.linalg.eigh(0.5 * (a + a.T))
        return (v / np.maximum(lam, 1e-12)) @ v.T
