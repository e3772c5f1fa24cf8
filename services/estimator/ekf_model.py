"""Process and measurement models of the vehicle EKF (thesis section 4.3, eq. 4.13-4.24).

State x = [p_x, p_y, theta, v_x, v_y, r] (+ optional gyro z-bias b_g) (+ optional GNSS position bias b_x, b_y):
p, theta in `enu` (theta from east, CCW), v, r in `body` (x forward, y left, origin at the IMU), b in enu.
R(theta) = [[c, s], [-s, c]] maps enu -> body. The layout follows from the dimension alone (StateLayout):
6 none, 7 gyro bias (index 6), 8 GNSS bias (6, 7), 9 both (b_g at 6, b at 7, 8).

Process (continuous): p' = R^T v, theta' = r, v' = a + [v_y r, -v_x r] + n_v, r' = n_r, b_g' = n_g,
b' = -b / tau + n_b (first-order Gauss-Markov, stationary sigma), with the IMU specific force a (body x/y) as
input. The GNSS bias is the error both antennas of one receiver share (atmosphere, ephemeris, RTK base): it
varies over tens of seconds, so treating it as white noise would make the filter overconfident.

The yaw rate's noise n_r is not white in continuous time but a yaw acceleration held constant over each gyro
sample interval (the piecewise-constant "discrete white noise acceleration" model, Bar-Shalom et al. 6.3.3):
over an interval dt, r gains w ~ N(0, q_r dt) and theta w dt / 2 with it (yaw_rate_noise). White n_r would
let theta diffuse by q_r dt^3 / 12 per interval even when the gyro pins r at both ends; with q_r large enough
to follow a car's yaw accelerations that is ~20x the gyro's angle random walk, and a filter that believes it
leans on the 10 Hz compass far more than it should.

Measurement functions return (z_hat, H) with H the analytic Jacobian (m x n).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.common.angles import wrap

PX, PY, TH, VX, VY, YR, BG = range(7)
BASE_DIM = 6
BASE_NAMES = ("p_x", "p_y", "theta", "v_x", "v_y", "r")


class ModelError(ValueError):
    """Bad model input: unknown measurement kind, missing mounting parameter."""


@dataclass(frozen=True)
class StateLayout:
    """Which optional states exist; bg / gb: index of the gyro bias / the first GNSS bias state (-1: none)."""

    gyro_bias: bool = False
    gnss_bias: bool = False

    @property
    def dim(self) -> int:
        return BASE_DIM + self.gyro_bias + 2 * self.gnss_bias

    @property
    def bg(self) -> int:
        return BASE_DIM if self.gyro_bias else -1

    @property
    def gb(self) -> int:
        return BASE_DIM + self.gyro_bias if self.gnss_bias else -1

    @property
    def names(self) -> tuple[str, ...]:
        """The states in order (what a filter snapshot carries, to refuse one of another layout)."""
        return BASE_NAMES + ("b_g",) * self.gyro_bias + ("b_x", "b_y") * self.gnss_bias

    @classmethod
    def of_dim(cls, dim: int) -> StateLayout:
        layout = _LAYOUTS.get(dim)
        if layout is None:
            raise ModelError(f"no state layout has {dim} states (6 to 9)")
        return layout


_LAYOUTS = {lay.dim: lay for lay in (StateLayout(g, b) for g in (False, True) for b in (False, True))}


@dataclass(frozen=True)
class SensorMount:
    """Where a sensor sits on the car and how it is turned.

    p: position in `body` (m); angle: mounting angle theta_s (rad) — for a wheel the steering angle of that
    wheel at the measurement time (0 for rear wheels); radius: wheel radius (m), wheel speed only.
    """

    name: str
    p: tuple[float, float] = (0.0, 0.0)
    angle: float = 0.0
    radius: float = 0.0

    @classmethod
    def coerce(cls, params: SensorMount | Mapping[str, Any] | None, default_name: str) -> SensorMount:
        if params is None:
            return cls(default_name)
        if isinstance(params, SensorMount):
            return params
        if isinstance(params, Mapping):
            p = params.get("p", (0.0, 0.0))
            if len(p) != 2:
                raise ModelError(f"mount position needs 2 components, got {p!r}")
            return cls(
                name=str(params.get("name", default_name)),
                p=(float(p[0]), float(p[1])),
                angle=float(params.get("angle", 0.0)),
                radius=float(params.get("radius", 0.0)),
            )
        raise ModelError(f"sensor params must be a SensorMount or a mapping, got {type(params).__name__}")


@dataclass(frozen=True)
class ProcessNoise:
    """Continuous-time noise spectral densities.

    accel_density: IMU accelerometer white noise (m/s^2/sqrt(Hz)); per-sample sigma = density * sqrt(rate).
    q_v: extra velocity random walk for model error, n_v (m^2/s^3). q_r: yaw-rate random walk, n_r (rad^2/s^3).
    q_bg: gyro bias random walk (rad^2/s^3), used with the bias state only.
    gnss_bias_sigma (m), gnss_bias_tau_s (s): stationary sigma and time constant of the GNSS bias.
    No defaults: the estimator's are EstimatorSettings' (settings.py), the one place of them.
    """

    accel_density: float
    q_v: float
    q_r: float
    q_bg: float
    gnss_bias_sigma: float
    gnss_bias_tau_s: float

    def diagonal(self, dim: int) -> np.ndarray:
        """Noise PSD per state (zero on p and theta); 2 sigma^2 / tau on the GNSS bias; q_r on r, which enters
        per gyro interval (yaw_rate_noise), not through half_q."""
        lay = StateLayout.of_dim(dim)
        q = [0.0, 0.0, 0.0, self.q_v + self.accel_density**2, self.q_v + self.accel_density**2, self.q_r]
        if lay.gyro_bias:
            q.append(self.q_bg)
        if lay.gnss_bias:
            q += [2.0 * self.gnss_bias_sigma**2 / self.gnss_bias_tau_s] * 2
        return np.array(q)

    def gnss_decay(self, dt: float) -> float:
        """exp(-dt / tau): the GNSS bias's transition over dt."""
        return math.exp(-dt / self.gnss_bias_tau_s)

    def half_q(self, dim: int, dt: float) -> np.ndarray:
        """Q_h = Qc dt / 2 (diagonal) for the trapezoidal prediction F (P + Q_h) F^T + Q_h, zero on r (see
        yaw_rate_noise). On the GNSS bias the exact discrete value sigma^2 (1 - a^2) / (1 + a^2),
        a = gnss_decay(dt): the stationary variance is then sigma^2 for every step length (the trapezoid
        alone would drift from it at long steps)."""
        h = self.diagonal(dim) * (0.5 * dt)
        h[YR] = 0.0
        gb = StateLayout.of_dim(dim).gb
        if gb >= 0:
            a2 = self.gnss_decay(dt) ** 2
            h[gb:gb + 2] = self.gnss_bias_sigma**2 * (1.0 - a2) / (1.0 + a2)
        return h


@dataclass(frozen=True)
class InitialSigmas:
    """Standard deviations of P_initial (eq. 4.19); `theta_unknown` when no heading is available at start."""

    p: float = 1.0
    theta: float = 0.05
    theta_unknown: float = math.pi
    v: float = 5.0
    r: float = 0.2
    bg: float = 0.02

    def covariance(self, dim: int, heading_known: bool = True, gnss_bias: float = 0.0) -> np.ndarray:
        """P_initial; gnss_bias: the GNSS bias's sigma (its stationary one: nothing is known at start)."""
        lay = StateLayout.of_dim(dim)
        th = self.theta if heading_known else self.theta_unknown
        d = [self.p, self.p, th, self.v, self.v, self.r]
        if lay.gyro_bias:
            d.append(self.bg)
        if lay.gnss_bias:
            d += [gnss_bias, gnss_bias]
        return np.diag(np.square(d))


# ---------------------------------------------------------------- process


def f_continuous(x: np.ndarray, accel: tuple[float, float]) -> np.ndarray:
    """Noise-free state derivative (eq. 4.18)."""
    th, vx, vy, r = x[TH], x[VX], x[VY], x[YR]
    c, s = math.cos(th), math.sin(th)
    dx = np.zeros(len(x))
    dx[PX] = c * vx - s * vy
    dx[PY] = s * vx + c * vy
    dx[TH] = r
    dx[VX] = accel[0] + vy * r
    dx[VY] = accel[1] - vx * r
    return dx


def jacobian_continuous(x: np.ndarray) -> np.ndarray:
    """A = df/dx of eq. 4.18 (eq. 4.8 before discretisation)."""
    th, vx, vy, r = x[TH], x[VX], x[VY], x[YR]
    c, s = math.cos(th), math.sin(th)
    a = np.zeros((len(x), len(x)))
    a[PX, TH], a[PX, VX], a[PX, VY] = -s * vx - c * vy, c, -s
    a[PY, TH], a[PY, VX], a[PY, VY] = c * vx - s * vy, s, c
    a[TH, YR] = 1.0
    a[VX, VY], a[VX, YR] = r, vy
    a[VY, VX], a[VY, YR] = -r, -vx
    return a


def discrete_step(
    x: np.ndarray, accel: tuple[float, float], dt: float, f_out: np.ndarray | None = None, gnss_decay: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """One second-order step of the process over dt; returns (x_next, F) with F its exact Jacobian.

    v is advanced by Euler, p by the midpoint rule with heading and velocity at dt/2, a GNSS bias (dim 8, 9)
    multiplied by gnss_decay (ProcessNoise.gnss_decay(dt)). F is written into f_out when given (it must be
    the identity outside the entries set here, as a fresh F from this function is).
    """
    xl = x.tolist()  # plain floats: numpy scalar arithmetic is several times slower
    px, py, th, vx, vy, r = xl[:6]
    h = 0.5 * dt
    ax = accel[0] + vy * r
    ay = accel[1] - vx * r
    c, s = math.cos(th + r * h), math.sin(th + r * h)
    mx, my = vx + h * ax, vy + h * ay
    gx, gy = c * mx - s * my, s * mx + c * my  # midpoint velocity in enu
    xl[:5] = (px + gx * dt, py + gy * dt, wrap(th + r * dt), vx + ax * dt, vy + ay * dt)
    n = len(xl)
    f = np.eye(n) if f_out is None else f_out
    hr = h * r
    entries = (  # rows, cols in _F_CELLS; one put() for all of them
        -gy * dt, (c + s * hr) * dt, (c * hr - s) * dt, (-gy * h + (c * vy + s * vx) * h) * dt,
        gx * dt, (s - c * hr) * dt, (s * hr + c) * dt, (gx * h + (s * vy - c * vx) * h) * dt,
        dt, r * dt, vy * dt, -r * dt, -vx * dt)
    if n >= 8:
        xl[-2] *= gnss_decay
        xl[-1] *= gnss_decay
        entries += (gnss_decay, gnss_decay)
    f.put(_F_ENTRIES[n], entries)
    return np.array(xl), f


# the entries of F that discrete_step writes, and their flat indices per state dimension
_F_CELLS = ((0, 2), (0, 3), (0, 4), (0, 5), (1, 2), (1, 3), (1, 4), (1, 5), (2, 5), (3, 4), (3, 5), (4, 3), (4, 5))
_F_ENTRIES = {n: np.array([i * n + j for i, j in _F_CELLS] + ([(n - 2) * (n + 1), (n - 1) * (n + 1)] if n >= 8 else []))
              for n in range(BASE_DIM, BASE_DIM + 4)}  # + the GNSS bias's diagonal


def yaw_rate_noise(dim: int, interval_s: float, q_r: float) -> np.ndarray:
    """Q of one gyro interval dt of constant yaw acceleration w / dt, w ~ N(0, q_r dt): g g^T with g on
    (theta, r) = sqrt(q_r dt) (dt / 2, 1), rank one. Left out: v's share (w dt / 2 turns v, ~4 % of v's own
    noise per interval at 15 m/s) and p's (second order in dt); the Jacobian couples them on the next steps."""
    g = math.sqrt(q_r * interval_s) * np.array([0.5 * interval_s, 1.0])
    q = np.zeros((dim, dim))
    q[np.ix_((TH, YR), (TH, YR))] = np.multiply.outer(g, g)
    return q


# ---------------------------------------------------------------- measurements

MeasFn = Callable[[np.ndarray, SensorMount], tuple[np.ndarray, np.ndarray]]


def h_gnss(x: np.ndarray, m: SensorMount) -> tuple[np.ndarray, np.ndarray]:
    """Antenna position in enu: p + R(theta)^T p_s (eq. 4.20), + b when the GNSS bias state is present."""
    n = len(x)
    c, s = math.cos(x[TH]), math.sin(x[TH])
    sx, sy = m.p
    zx, zy = x[PX] + c * sx - s * sy, x[PY] + s * sx + c * sy
    jac = np.zeros((2, n))
    if n >= 8:
        zx += x[n - 2]
        zy += x[n - 1]
        jac[0, n - 2] = jac[1, n - 1] = 1.0
    z = np.array([zx, zy])
    jac[0, PX] = 1.0
    jac[1, PY] = 1.0
    jac[0, TH] = -s * sx - c * sy
    jac[1, TH] = c * sx - s * sy
    return z, jac


def h_heading(x: np.ndarray, m: SensorMount) -> tuple[np.ndarray, np.ndarray]:
    """Dual-antenna heading theta + theta_s (eq. 4.21), wrapped; the residual must be wrapped too."""
    jac = np.zeros((1, len(x)))
    jac[0, TH] = 1.0
    return np.array([wrap(x[TH] + m.angle)]), jac


def _point_velocity(x: np.ndarray, m: SensorMount) -> tuple[float, float, float, float, float, float]:
    """Velocity of the mount point (v + r x p_s) turned into the sensor frame by R(angle).

    Returns (z_x, z_y, dz_x/dr, dz_y/dr, c, s); dz/dv is R(angle) = [[c, s], [-s, c]].
    """
    c, s = math.cos(m.angle), math.sin(m.angle)
    sx, sy = m.p
    xl = x.tolist()  # plain floats: numpy scalar arithmetic is several times slower
    vx, vy, r = xl[VX], xl[VY], xl[YR]
    ux, uy = vx - r * sy, vy + r * sx
    return c * ux + s * uy, -s * ux + c * uy, -c * sy + s * sx, s * sy + c * sx, c, s


def h_correvit(x: np.ndarray, m: SensorMount) -> tuple[np.ndarray, np.ndarray]:
    """Optical ground speed R(theta_s)(v + r [-p_s,y, p_s,x]) (eq. 4.22)."""
    zx, zy, dxr, dyr, c, s = _point_velocity(x, m)
    jac = np.zeros((2, len(x)))
    jac[0, VX], jac[0, VY], jac[0, YR] = c, s, dxr
    jac[1, VX], jac[1, VY], jac[1, YR] = -s, c, dyr
    return np.array([zx, zy]), jac


def h_wheel(x: np.ndarray, m: SensorMount) -> tuple[np.ndarray, np.ndarray]:
    """Wheel angular speed: longitudinal wheel-centre velocity (steered by `angle`) / radius (rad/s)."""
    if m.radius <= 0.0:
        raise ModelError(f"wheel {m.name!r} needs a positive radius, got {m.radius}")
    zx, _, dxr, _, c, s = _point_velocity(x, m)
    k = 1.0 / m.radius
    jac = np.zeros((1, len(x)))
    jac[0, VX], jac[0, VY], jac[0, YR] = c * k, s * k, dxr * k
    return np.array([zx * k]), jac


def h_yaw_rate(x: np.ndarray, m: SensorMount) -> tuple[np.ndarray, np.ndarray]:
    """Gyro z: r (eq. 4.23), plus b_g when the bias state is present."""
    jac = np.zeros((1, len(x)))
    jac[0, YR] = 1.0
    z = x[YR]
    if StateLayout.of_dim(len(x)).gyro_bias:
        jac[0, BG] = 1.0
        z += x[BG]
    return np.array([z]), jac


def h_lidar_odometry(x: np.ndarray, m: SensorMount) -> tuple[np.ndarray, np.ndarray]:
    """kiss-icp's relative pose over one scan interval as the mean body velocity at the IMU and the yaw rate
    (v_x, v_y, r) at the interval's midpoint (measurements.lidar_velocity converts the pose; the scans are in
    body, origin at the IMU): linear."""
    jac = np.zeros((3, len(x)))
    jac[0, VX] = jac[1, VY] = jac[2, YR] = 1.0
    return np.array([x[VX], x[VY], x[YR]]), jac


def h_pose(x: np.ndarray, m: SensorMount) -> tuple[np.ndarray, np.ndarray]:
    """A pose of the body origin in enu (p_x, p_y, theta): SLAM's, carried from its map into enu
    (services/estimator/map_frame.py); theta wrapped, the residual must be wrapped too. No GNSS bias: the map is
    not seen through the receiver."""
    jac = np.zeros((3, len(x)))
    jac[0, PX] = jac[1, PY] = jac[2, TH] = 1.0
    return np.array([x[PX], x[PY], wrap(x[TH])]), jac


MEASUREMENTS: dict[str, MeasFn] = {
    "gnss": h_gnss,
    "heading": h_heading,
    "correvit": h_correvit,
    "wheel": h_wheel,
    "yaw_rate": h_yaw_rate,
    "lidar_odometry": h_lidar_odometry,
    "slam_pose": h_pose,
}
# The one tie-break table of events and inputs sharing a stamp: the process input first, heading before GNSS
# (initialisation), Correvit and steering (an input, not a measurement) before the wheels.
RANK: dict[str, int] = {"imu": 0, "heading": 1, "gnss": 2, "correvit": 3, "steering": 4, "wheel": 5, "yaw_rate": 6,
                        "lidar_odometry": 7, "slam_pose": 8}
MEAS_DIM: dict[str, int] = {"gnss": 2, "heading": 1, "correvit": 2, "wheel": 1, "yaw_rate": 1, "lidar_odometry": 3,
                            "slam_pose": 3}
ANGULAR: dict[str, int] = {"heading": 0, "slam_pose": 2}  # kind -> the index of its angle (wrapped residual)


def measure(kind: str, x: np.ndarray, mount: SensorMount) -> tuple[np.ndarray, np.ndarray]:
    """(z_hat, H) of measurement `kind` at state x."""
    fn = MEASUREMENTS.get(kind)
    if fn is None:
        raise ModelError(f"unknown measurement kind {kind!r}; known: {sorted(MEASUREMENTS)}")
    return fn(x, mount)
