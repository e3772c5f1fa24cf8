"""Synthetic drive for the estimator tests and bench: a constant-speed circle, then a slalom.

Truth is analytic in heading, body velocity and yaw rate; position is integrated on an 8 kHz grid (every
sensor stamp lies on it). Sensors are sampled from truth with known white noise, consistent with the
models of services.estimator.ekf_model (the IMU is the body origin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.angles import wrap
from services.estimator.ekf import GatingConfig
from services.estimator.ekf_model import InitialSigmas, ProcessNoise, SensorMount
from services.estimator.fusion import FusionConfig, FusionCore

NS = 1_000_000_000
GRID_NS = 125_000  # 8 kHz truth grid
T0_NS = 1_400_000_000 * NS  # a GPS-like epoch, far from 0


@dataclass(frozen=True)
class DriveSpec:
    duration_s: float = 20.0
    t_circle_s: float = 8.0
    speed: float = 10.0
    yaw_rate: float = 0.5
    slalom_period_s: float = 5.0
    slip: float = 0.6  # v_y = -slip * r
    theta0: float = -1.06  # the slalom then weaves about +-pi (8 s at 0.5 rad/s -> 2.94 rad)
    seed: int = 1
    accel_sigma: float = 0.05
    gyro_sigma: float = 0.005
    gyro_bias: float = 0.0
    gnss_sigmas: tuple[float, float] = (0.02, 0.05)
    heading_sigma: float = math.radians(0.3)
    correvit_sigma: float = 0.03
    wheel_sigma: float = 0.1
    gnss_outage_s: tuple[float, float] | None = None
    gnss_jumps: tuple[tuple[float, float, float], ...] = ()  # (time, dx, dy) on antenna 0, one epoch
    gnss_step: tuple[float, float, float] | None = None  # (from time, dx, dy) on both antennas
    wheels: bool = True


ANTENNAS = (
    SensorMount("gnss_left", (-0.5, 0.5)),
    SensorMount("gnss_right", (-0.5, -0.5)),
)
HEADING = SensorMount("heading", angle=0.05)
CORREVIT = SensorMount("correvit", (1.2, 0.0), angle=0.03)
WHEELBASE_FRONT_X, WHEEL_REAR_X, WHEEL_HALF_TRACK, WHEEL_RADIUS = 0.9, -0.63, 0.6, 0.23
WHEEL_POS = {
    "wheel_fl": (WHEELBASE_FRONT_X, WHEEL_HALF_TRACK),
    "wheel_fr": (WHEELBASE_FRONT_X, -WHEEL_HALF_TRACK),
    "wheel_rl": (WHEEL_REAR_X, WHEEL_HALF_TRACK),
    "wheel_rr": (WHEEL_REAR_X, -WHEEL_HALF_TRACK),
}


@dataclass
class Drive:
    spec: DriveSpec
    t: np.ndarray  # grid time (s from start)
    truth: np.ndarray  # (N, 6) true state on the grid
    events: list[tuple] = field(default_factory=list)  # in measurement-time order
    raw_gnss_body: list[tuple[int, str, np.ndarray]] = field(default_factory=list)

    def truth_at(self, stamp_ns: int) -> np.ndarray:
        return self.truth[(stamp_ns - T0_NS) // GRID_NS]


def make_drive(spec: DriveSpec) -> Drive:
    rng = np.random.default_rng(spec.seed)
    n = round(spec.duration_s * NS / GRID_NS) + 1
    t = np.arange(n) * (GRID_NS / NS)
    w = 2 * math.pi / spec.slalom_period_s
    tc, rc = spec.t_circle_s, spec.yaw_rate
    late = t >= tc
    tau = np.where(late, t - tc, 0.0)
    r = np.where(late, rc * np.cos(w * tau), rc)
    r_dot = np.where(late, -rc * w * np.sin(w * tau), 0.0)
    theta = spec.theta0 + np.where(late, rc * tc + rc / w * np.sin(w * tau), rc * t)
    vx = spec.speed + 0.5 * np.sin(0.3 * t)
    vx_dot = 0.15 * np.cos(0.3 * t)
    vy = -spec.slip * r
    vy_dot = -spec.slip * r_dot
    ax = vx_dot - vy * r
    ay = vy_dot + vx * r
    c, s = np.cos(theta), np.sin(theta)
    ve, vn = c * vx - s * vy, s * vx + c * vy
    dt = GRID_NS / NS
    px = np.concatenate([[0.0], np.cumsum(0.5 * (ve[1:] + ve[:-1]) * dt)])
    py = np.concatenate([[0.0], np.cumsum(0.5 * (vn[1:] + vn[:-1]) * dt)])
    truth = np.stack([px, py, wrap(theta), vx, vy, r], axis=1)
    drive = Drive(spec, t, truth)
    ev = drive.events

    def stamp(i: int) -> int:
        return T0_NS + i * GRID_NS

    for i in range(0, n, 10):  # IMU 800 Hz
        acc = (ax[i] + rng.normal(0, spec.accel_sigma), ay[i] + rng.normal(0, spec.accel_sigma))
        ev.append(("imu", stamp(i), acc, r[i] + spec.gyro_bias + rng.normal(0, spec.gyro_sigma)))
    for i in range(4, n, 32):  # Correvit 250 Hz
        m = CORREVIT
        cs, ss = math.cos(m.angle), math.sin(m.angle)
        ux, uy = vx[i] - r[i] * m.p[1], vy[i] + r[i] * m.p[0]
        z = np.array([cs * ux + ss * uy, -ss * ux + cs * uy]) + rng.normal(0, spec.correvit_sigma, 2)
        ev.append(("correvit", stamp(i), z, spec.correvit_sigma**2, m))
    if spec.wheels:
        for i in range(24, n, 80):  # wheels 100 Hz, front wheels steered (kinematic angle)
            delta = math.atan2(r[i] * (WHEELBASE_FRONT_X - WHEEL_REAR_X), vx[i])
            for name, (wx, wy) in WHEEL_POS.items():
                ang = delta if wx > 0 else 0.0
                ux, uy = vx[i] - r[i] * wy, vy[i] + r[i] * wx
                om = (math.cos(ang) * ux + math.sin(ang) * uy) / WHEEL_RADIUS
                m = SensorMount(name, (wx, wy), angle=ang, radius=WHEEL_RADIUS)
                ev.append(("wheel", stamp(i), [om + rng.normal(0, spec.wheel_sigma)], spec.wheel_sigma**2, m))
    jumps = {round(tj * NS / GRID_NS / 800) * 800 + 16: (dx, dy) for tj, dx, dy in spec.gnss_jumps}
    for i in range(16, n, 800):  # GNSS + heading 10 Hz
        ti = t[i]
        if spec.gnss_outage_s is not None and spec.gnss_outage_s[0] <= ti < spec.gnss_outage_s[1]:
            continue
        for k, m in enumerate(ANTENNAS):
            sig = spec.gnss_sigmas[k]
            ant = np.array([px[i] + c[i] * m.p[0] - s[i] * m.p[1], py[i] + s[i] * m.p[0] + c[i] * m.p[1]])
            z = ant + rng.normal(0, sig, 2)
            if k == 0 and i in jumps:
                z = z + np.array(jumps[i])
            if spec.gnss_step is not None and ti >= spec.gnss_step[0]:
                z = z + np.array(spec.gnss_step[1:])
            ev.append(("gnss", stamp(i), z, sig**2, m))
            drive.raw_gnss_body.append((stamp(i), m.name, z - (ant - truth[i, :2])))
        zh = wrap(theta[i] + HEADING.angle + rng.normal(0, spec.heading_sigma))
        ev.append(("heading", stamp(i), [zh], spec.heading_sigma**2, HEADING))
    rank = {"imu": 0, "heading": 1, "gnss": 2, "correvit": 3, "wheel": 4}
    ev.sort(key=lambda e: (e[1], rank[e[0]]))
    return drive


def filter_config(spec: DriveSpec, gyro_bias: bool = False, **kw: object) -> FusionConfig:
    """Filter tuned consistently with the generator's noise."""
    noise = ProcessNoise(accel_density=spec.accel_sigma * math.sqrt(1 / 800), q_v=1e-6, q_r=0.1, q_bg=1e-8,
                         gnss_bias_sigma=0.015, gnss_bias_tau_s=60.0)
    values: dict = {"gnss_bias": False, "gyro_scale_var": 0.0, "window_s": 0.5, "max_future_s": 1.0, **kw}
    return FusionConfig(
        noise=noise,
        gating=GatingConfig(probability=0.9999, readmit_after=10),
        initial=InitialSigmas(p=0.1, theta=0.02, v=12.0, r=0.05, bg=0.03),
        gyro_bias=gyro_bias,
        gyro_sigma=spec.gyro_sigma,
        **values,
    )


def feed(core: FusionCore, event: tuple) -> bool:
    if event[0] == "imu":
        return core.add_imu(event[1], event[2], event[3])
    return core.add_measurement(event[0], event[1], event[2], event[3], event[4])


@dataclass
class RunResult:
    stamps: list[int]
    x: np.ndarray
    P: np.ndarray
    core: FusionCore


def run_ordered(drive: Drive, config: FusionConfig, every_imu: int = 8) -> RunResult:
    """Feed the drive in time order, sampling the causal estimate after every `every_imu`-th IMU sample."""
    core = FusionCore(config)
    stamps, xs, ps = [], [], []
    n_imu = 0
    for e in drive.events:
        feed(core, e)
        if e[0] == "imu":
            n_imu += 1
            if n_imu % every_imu == 0 and core.initialised:
                est = core.estimate()
                stamps.append(est.stamp_ns)
                xs.append(est.x)
                ps.append(est.P)
    return RunResult(stamps, np.array(xs), np.array(ps), core)


def errors(drive: Drive, stamps: list[int], x: np.ndarray) -> np.ndarray:
    """Estimate minus truth (heading wrapped) for the first six states."""
    truth = np.array([drive.truth_at(s) for s in stamps])
    e = x[:, :6] - truth
    e[:, 2] = (e[:, 2] + math.pi) % (2 * math.pi) - math.pi
    return e
