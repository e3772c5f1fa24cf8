"""The one module that maps the estimator's inputs to filter measurements: (kind, z, R, mounting) per input in
measurement-time order, with the state the mapping needs (the newest steering angle, gyro yaw rate and Correvit
velocity, the inputs' message intervals) and the wheels' slip check.

Input names (what the counters and timeouts say: imu, gnss1, gnss2, heading, correvit, steering, wheels) are
translated to filter kinds (imu, gnss, heading, correvit, wheel) and mountings here, once; inputs sharing a
stamp are ordered by their kind's place in ekf_model.RANK, the one tie-break table (the filter's too).

Wheel speeds are fused with the steering angle (front wheels) and only when they agree with the newest Correvit
velocity (carried to the wheel with the gyro yaw rate) within the slip threshold.

The optional inputs (EstimatorSettings.inputs): kiss-icp's relative pose between consecutive scans as the mean
body velocity and yaw rate over the interval, at its midpoint (lidar_velocity); SLAM's pose on its frozen map,
carried into enu and fused only while GNSS is lost (map_frame.py says why: nothing counted twice).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from services.estimator.ekf_model import SensorMount
from services.estimator.map_frame import MapFrame
from services.estimator.settings import EstimatorSettings, Geometry
from services.runtime.stats import Counts

NS = 1_000_000_000
# input name -> its kind (ekf_model.RANK orders both at one stamp)
KIND = {"imu": "imu", "heading": "heading", "gnss1": "gnss", "gnss2": "gnss", "correvit": "correvit",
        "steering": "steering", "wheels": "wheel", "lidar_odometry": "lidar_odometry", "slam_pose": "slam_pose"}
INPUTS = tuple(KIND)
WHEEL_NAMES = ("wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
# emit(input name, kind, stamp, z, R, mount, R as the event log gives it): one measurement for the filter
Emit = Callable[[str, str, int, tuple, "np.ndarray | None", SensorMount, object], None]
# the filter as the SLAM pose's mapping needs it: (x, P) at a stamp (None: none there), and whether GNSS was lost
StateAt = Callable[[int], "tuple[np.ndarray, np.ndarray] | None"]
GnssLost = Callable[[int], bool]


def lidar_velocity(delta: tuple[float, float, float], cov: np.ndarray, dt: float) -> tuple[tuple, np.ndarray]:
    """kiss-icp's relative pose (dx, dy in body at the interval's start, dtheta) over dt -> the mean body velocity
    and yaw rate (v_x, v_y, r) with its covariance (first order). For a constant body velocity v and yaw rate r
    the displacement is dt sinc(phi / 2) R(phi / 2) v, phi = r dt: v = R(-phi / 2) d / (dt sinc(phi / 2))."""
    dx, dy, phi = delta
    h = 0.5 * phi
    sinc = math.sin(h) / h if abs(h) > 1e-9 else 1.0
    k = 1.0 / (dt * sinc)
    c, s = math.cos(h), math.sin(h)
    vx, vy = k * (c * dx + s * dy), k * (-s * dx + c * dy)
    # dv/dphi: the rotation's -1/2 J v, and the sinc's -(d sinc / dphi) / sinc v (J = [[0, -1], [1, 0]])
    dsinc = 0.5 * (math.cos(h) - sinc) / h if abs(h) > 1e-9 else 0.0
    g = -dsinc / sinc
    jac = np.array([[k * c, k * s, 0.5 * vy + g * vx],
                    [-k * s, k * c, -0.5 * vx + g * vy],
                    [0.0, 0.0, 1.0 / dt]])
    return (vx, vy, phi / dt), jac @ cov @ jac.T


class _Interval:
    """A running mean of one input's message interval [s] (what one sample's share of a correlated error
    is measured in)."""

    __slots__ = ("_last", "mean_s")

    def __init__(self, nominal_s: float) -> None:
        self.mean_s = nominal_s
        self._last: int | None = None

    def see(self, stamp: int) -> float:
        last, self._last = self._last, stamp
        if last is not None and 0 < stamp - last < NS:
            self.mean_s += 0.05 * ((stamp - last) / NS - self.mean_s)
        return self.mean_s


class Measurements:
    """Released inputs (name, stamp, values, in measurement-time order) -> measurements, through `emit`."""

    def __init__(self, settings: EstimatorSettings, geometry: Geometry, imu_name: str, counts: Counts,
                 state_at: StateAt | None = None, gnss_lost: GnssLost | None = None) -> None:
        st, g = settings, geometry
        self.settings, self.geometry, self.counts = st, g, counts
        self._correvit_timeout = round(st.timeouts_s.get("correvit", 1.0) * NS)
        self._gnss_floor2 = st.gnss_std_floor_m**2
        self._gnss_bias_var = st.gnss_bias_std_m**2 if st.gnss_bias and st.gnss_std_includes_bias else 0.0
        self._gnss_mounts = {f"gnss{i + 1}": SensorMount(f"gnss{i + 1}", p) for i, p in enumerate(g.gnss)}
        self._heading_mount = SensorMount("heading", angle=g.heading_angle)
        self._correvit_mount = SensorMount("correvit", g.correvit, g.correvit_angle)
        self.imu_mount = SensorMount(imu_name)
        self._cv_c, self._cv_s = math.cos(g.correvit_angle), math.sin(g.correvit_angle)
        self._wheel_slip2 = (st.wheel_model_std_mps / g.wheel_radius) ** 2
        self._rear_mounts = {i: SensorMount(WHEEL_NAMES[i], g.wheels[i], 0.0, g.wheel_radius) for i in (2, 3)}
        self._front_mounts: dict[tuple[int, float], SensorMount] = {}
        self.steer = 0.0
        self.gyro_z = 0.0
        self._correvit: tuple[int, float, float] | None = None  # stamp, body v at the IMU
        self.wheel_slip = False
        self._wheel_interval = _Interval(0.01)  # the wheel message interval (for the slip's R)
        self._correvit_interval = _Interval(1.0 / 250.0)
        self._lidar_mount = SensorMount("lidar_odometry")
        self._lidar_floor = np.diag([st.lidar_odometry_std_floor_m**2] * 2 + [st.lidar_odometry_std_floor_rad**2])
        self._slam_mount = SensorMount("slam_pose")
        self._slam_floor = np.diag([st.slam_pose_std_floor_m**2] * 2 + [st.slam_pose_std_floor_rad**2])
        self._slam_interval = _Interval(0.1)
        self.map_frame = MapFrame(st.slam_frame_tau_s, st.slam_offset_tau_s, st.slam_frame_min_s)
        self._state_at, self._gnss_lost = state_at, gnss_lost

    def map(self, name: str, stamp: int, v: tuple, emit: Emit) -> None:
        """The measurements of one released input (values as the core's handlers extract them)."""
        if name == "imu":
            self.gyro_z = v[2]
            emit("imu", "imu", stamp, v, None, self.imu_mount, None)
        elif name == "gnss1" or name == "gnss2":
            floor2, k, b2 = self._gnss_floor2, self.settings.gnss_std_inflation, self._gnss_bias_var
            sn, se = k * v[2], k * v[3]
            rd = (max(floor2, se * se - b2), max(floor2, sn * sn - b2))
            emit(name, "gnss", stamp, v[:2], np.array([[rd[0], 0.0], [0.0, rd[1]]]), self._gnss_mounts[name], rd)
        elif name == "heading":
            s = max(self.settings.heading_std_floor_rad, v[1])
            emit(name, "heading", stamp, v[:1], np.array([[s * s]]), self._heading_mount, s * s)
        elif name == "correvit":
            r = self._correvit_r(stamp, v)
            emit(name, "correvit", stamp, v, r, self._correvit_mount, r)
            self._remember_correvit(stamp, v)
        elif name == "steering":
            self.steer = v[0]
        elif name == "wheels":
            self._wheels(stamp, v, emit)
        elif name == "lidar_odometry":
            self._lidar(stamp, v, emit)
        elif name == "slam_pose":
            self._slam(stamp, v, emit)

    def _lidar(self, stamp: int, v: tuple, emit: Emit) -> None:
        """v: dx, dy, dtheta, the 9 entries of their covariance, the interval [s]; stamp: its midpoint."""
        st = self.settings
        dt = v[12]
        if not 0.0 < dt <= st.lidar_odometry_max_interval_s:
            self._reject("lidar_odometry.interval")
            return
        cov = st.lidar_odometry_cov_scale * np.array(v[3:12]).reshape(3, 3) + self._lidar_floor
        z, r = lidar_velocity(v[:3], 0.5 * (cov + cov.T), dt)
        emit("lidar_odometry", "lidar_odometry", stamp, z, r, self._lidar_mount, None)

    def _slam(self, stamp: int, v: tuple, emit: Emit) -> None:
        """v: x, y, theta on the frozen map, the 9 entries of their covariance. While GNSS is fused the pair (pose,
        the estimator's state) teaches the map -> enu transform; while it is lost the pose is fused through it
        (map_frame.py)."""
        if self._state_at is None or self._gnss_lost is None:
            return
        interval = self._slam_interval.see(stamp)
        pose, cov = np.array(v[:3]), np.array(v[3:12]).reshape(3, 3)
        state = self._state_at(stamp)
        if state is None:
            return
        frame = self.map_frame
        if not self._gnss_lost(stamp):
            frame.learn(stamp, pose, state[0], state[1])
            return
        if not frame.ready:
            self._reject("slam_pose.no_frame")
            return
        z, r = frame.to_enu(pose, cov + self._slam_floor)
        r = r * (1.0 + 2.0 * self.settings.slam_pose_tau_s / interval) + frame.common_r(state[1][:3, :3])
        emit("slam_pose", "slam_pose", stamp, z, r, self._slam_mount, None)

    def _reject(self, reason: str) -> None:
        """As ServiceCore.reject (the core's counts)."""
        self.counts[f"rejected.{reason}"] += 1
        self.counts["rejected"] += 1

    def _correvit_r(self, stamp: int, v: tuple) -> np.ndarray:
        """Speed error along the velocity, angle error across it (white plus the systematic scale and mounting
        errors, correlated over systematic_tau_s), plus an isotropic floor (sensor frame)."""
        st = self.settings
        speed2 = v[0] * v[0] + v[1] * v[1]
        k = 1.0 + 2.0 * st.systematic_tau_s / self._correvit_interval.see(stamp)
        a2 = (st.correvit_speed_rel**2 + k * st.correvit_scale_std**2) * speed2
        b2 = (st.correvit_angle_std_rad**2 + k * st.correvit_mount_std_rad**2) * speed2
        floor2 = st.correvit_std_floor_mps**2
        speed = math.sqrt(speed2)
        if speed < 1e-6:
            return np.diag([floor2 + a2, floor2 + b2])
        c, s = v[0] / speed, v[1] / speed
        return np.array([[c * c * a2 + s * s * b2 + floor2, c * s * (a2 - b2)],
                         [c * s * (a2 - b2), s * s * a2 + c * c * b2 + floor2]])

    def _remember_correvit(self, stamp: int, v: tuple) -> None:
        """Body velocity at the IMU from the Correvit and the gyro: v = R(theta_s)^T z - r x p_s."""
        c, s = self._cv_c, self._cv_s
        ux, uy = c * v[0] - s * v[1], s * v[0] + c * v[1]
        r = self.gyro_z
        px, py = self.geometry.correvit
        self._correvit = (stamp, ux + r * py, uy - r * px)

    def _wheel_variance(self, stamp: int) -> np.ndarray:
        """R of one wheel sample: sensor noise + the tyre slip, inflated for its correlation over the
        message interval (EstimatorSettings.wheel_slip_tau_s)."""
        st = self.settings
        inflation = 1.0 + 2.0 * st.wheel_slip_tau_s / self._wheel_interval.see(stamp)
        return np.array([[st.wheel_std_radps**2 + self._wheel_slip2 * inflation]])

    def _wheels(self, stamp: int, omega: tuple, emit: Emit) -> None:
        st, g = self.settings, self.geometry
        wheel_r = self._wheel_variance(stamp)
        ref = self._correvit
        fresh = ref is not None and stamp - ref[0] <= self._correvit_timeout
        r = self.gyro_z
        slip = False
        steer = self.steer
        for i, om in enumerate(omega):
            wx, wy = g.wheels[i]
            ang = steer if i < 2 else 0.0
            if fresh:
                assert ref is not None
                c, s = math.cos(ang), math.sin(ang)
                expected = c * (ref[1] - r * wy) + s * (ref[2] + r * wx)
                if abs(om * g.wheel_radius - expected) > st.wheel_slip_abs_mps + st.wheel_slip_rel * abs(expected):
                    slip = True
                    self.counts[f"wheel_slip.{WHEEL_NAMES[i]}"] += 1
                    continue
            emit("wheels", "wheel", stamp, (om,), wheel_r, self._wheel_mount(i, ang), None)
        self.wheel_slip = slip

    def _wheel_mount(self, i: int, angle: float) -> SensorMount:
        if i >= 2:
            return self._rear_mounts[i]
        key = (i, angle)
        m = self._front_mounts.get(key)
        if m is None:
            if len(self._front_mounts) > 4096:
                self._front_mounts.clear()
            m = self._front_mounts[key] = SensorMount(WHEEL_NAMES[i], self.geometry.wheels[i], angle,
                                                      self.geometry.wheel_radius)
        return m


def valid_r(r: np.ndarray) -> bool:
    """A finite R with a positive diagonal (a config floor of 0 or an infinite receiver std gives neither)."""
    if r.shape[0] == 1:
        return 0.0 < r[0, 0] < math.inf
    if r.shape[0] > 2:
        return bool(np.isfinite(r).all() and (np.diagonal(r) > 0.0).all())
    r00, r11 = r[0, 0], r[1, 1]
    return 0.0 < r00 < math.inf and 0.0 < r11 < math.inf and math.isfinite(r[0, 1])
