"""The estimator's settings, [services.estimator] of the car config (service.settings_from_config): the one place
of their defaults. The filter's own configuration (FusionConfig, ProcessNoise, GatingConfig) takes no defaults
for what is set here: EstimatorSettings.fusion_config() builds it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from schemas.enums import GnssFixType
from services.estimator.ekf import GatingConfig
from services.estimator.ekf_model import InitialSigmas, ProcessNoise
from services.estimator.fusion import FusionConfig

IMU_RATE_HZ = 800.0  # the VN-300's IMU output (thesis table 3.2)


@dataclass(frozen=True)
class Geometry:
    """Sensor positions in body (m) and angles (rad), from the car config (see service.geometry_from_config)."""

    gnss: tuple[tuple[float, float], tuple[float, float]] = ((-0.6, 0.0), (0.4, 0.0))
    heading_angle: float = 0.0  # theta_s: direction of the antenna baseline gnss2 - gnss1 in body
    correvit: tuple[float, float] = (0.8, 0.0)
    correvit_angle: float = 0.0
    wheels: tuple[tuple[float, float], ...] = ((1.0, 0.6), (1.0, -0.6), (-0.53, 0.59), (-0.53, -0.59))
    wheel_radius: float = 0.2


@dataclass(frozen=True)
class Inputs:
    """The optional inputs, one flag each ([services.estimator.inputs]; `--set services.estimator.inputs.NAME=
    false` is the A/B): kiss-icp's odometry (fsd/perception/lidar/odometry) and SLAM's pose on its frozen map
    (fsd/slam/pose). Off by default: docs/benchmarks.md has the figures that decided it."""

    lidar_odometry: bool = False
    slam_pose: bool = False


@dataclass(frozen=True)
class EstimatorSettings:
    """Everything tunable ([services.estimator], noise from [services.estimator.noise.*]); SI, angles rad."""

    output_rate_hz: float = 200.0
    history_s: float = 0.5
    output_delay_s: float = 0.0
    imu_wait_s: float = 0.1  # ticks wait this long (past the newest stamp) for a late IMU sample (reorder.py)
    max_future_s: float = 1.0
    reset_after_rejections: int = 400  # consecutive late/future messages that mean the time line jumped
    gyro_bias: bool = True
    # the GNSS error both antennas share: a 2-state first-order Gauss-Markov bias (.noise.gnss of the config)
    gnss_bias: bool = True
    gnss_bias_std_m: float = 0.015
    gnss_bias_tau_s: float = 60.0
    # process
    accel_density: float = 0.14e-3 * 9.80665  # m/s^2/sqrt(Hz)
    gyro_sigma: float = math.radians(0.0035) * math.sqrt(800.0)  # rad/s per sample
    # Systematic errors no state models (a scale factor, a mounting angle: constant per unit or per power-on).
    # White at 800 Hz (gyro) or 250 Hz (Correvit) they would average away to nothing and the filter would trust
    # the integrated rate or speed far beyond the sensor; each sample counts as 1 / (1 + 2 tau / dt) of an
    # independent one instead (as the wheels' slip below): over a window of tau the error is one error.
    gyro_scale_std: float = 0.001  # of the rate (VN-300 class MEMS gyro, factory calibrated: assumption)
    correvit_scale_std: float = 0.002  # of the speed (Correvit SF-II data sheet: < +-0.2 %)
    correvit_mount_std_rad: float = math.radians(0.2)  # mounting-angle tolerance about z
    systematic_tau_s: float = 1.0
    q_v: float = 1e-4
    q_r: float = 0.5
    q_bg: float = 1e-10
    initial: InitialSigmas = field(default_factory=InitialSigmas)
    gate_probability: float = 0.9999
    readmit_after: int = 10
    # measurements
    gnss_std_floor_m: float = 0.01
    gnss_std_inflation: float = 1.0
    # the receiver's pos_std covers its whole error: with the bias state, R is what the bias leaves of it
    gnss_std_includes_bias: bool = True
    gnss_min_fix: int = int(GnssFixType.FIX_3D)
    heading_std_floor_rad: float = math.radians(0.05)
    correvit_speed_rel: float = 0.002
    correvit_angle_std_rad: float = math.radians(0.2)
    correvit_std_floor_mps: float = 0.01
    wheel_std_radps: float = 0.05
    wheel_model_std_mps: float = 0.3  # longitudinal tyre slip of driven / braked / free-rolling wheels
    # the slip's correlation time: white, 4 wheels at 100 Hz would average it away (an overconfident velocity
    # and position); each sample counts as 1 / (1 + 2 tau / dt) of an independent one (R scaled up by that)
    wheel_slip_tau_s: float = 0.25
    wheel_slip_abs_mps: float = 0.3  # a wheel off the Correvit by more than abs + rel * speed is slipping
    wheel_slip_rel: float = 0.03
    inputs: Inputs = field(default_factory=Inputs)
    # kiss-icp's relative pose between consecutive scans, fused as the mean body velocity and yaw rate over the
    # interval at its midpoint (measurements.lidar_velocity); R from the message's covariance (the lidar's own
    # model, services/lidar/odometry.py) times the scale, plus the floors (per scan)
    lidar_odometry_cov_scale: float = 1.0
    lidar_odometry_std_floor_m: float = 0.005
    lidar_odometry_std_floor_rad: float = 0.0005
    lidar_odometry_max_interval_s: float = 0.25  # a longer step (scans lost) is no velocity: rejected `.interval`
    # SLAM's pose on a frozen map, fused while GNSS is lost only, through the map -> enu transform learnt while it
    # was not (services/estimator/map_frame.py, which says why)
    slam_pose_std_floor_m: float = 0.03  # the map's own error (cone positions), on top of the pose's covariance
    slam_pose_std_floor_rad: float = math.radians(0.2)
    slam_pose_tau_s: float = 0.5  # the localiser's memory: R of each pose scaled by 1 + 2 tau / interval
    slam_frame_tau_s: float = 30.0  # the map -> enu rotation: a running mean over this long while GNSS is fused
    slam_offset_tau_s: float = 1.0  # and its translation (the estimate follows the receiver's wandering error)
    slam_frame_min_s: float = 2.0  # GNSS-aided SLAM poses it needs before one is fused
    # health
    timeouts_s: dict[str, float] = field(default_factory=lambda: {
        "imu": 0.02, "gnss1": 0.5, "gnss2": 0.5, "heading": 0.5, "correvit": 0.05, "wheels": 0.05})
    dead_reckoning_s: float = 0.5
    # the whole filter (FilterSnapshot) every this many seconds of output ticks, for a warm restart; 0: never
    snapshot_period_s: float = 0.5

    def fusion_config(self) -> FusionConfig:
        return FusionConfig(
            noise=ProcessNoise(self.accel_density, self.q_v, self.q_r, self.q_bg, self.gnss_bias_std_m,
                               self.gnss_bias_tau_s),
            gating=GatingConfig(probability=self.gate_probability, readmit_after=self.readmit_after),
            initial=self.initial,
            gyro_bias=self.gyro_bias,
            gnss_bias=self.gnss_bias,
            gyro_sigma=self.gyro_sigma,
            gyro_scale_var=self.gyro_scale_std**2 * (1.0 + 2.0 * self.systematic_tau_s * IMU_RATE_HZ),
            window_s=self.history_s,
            max_future_s=self.max_future_s,
        )
