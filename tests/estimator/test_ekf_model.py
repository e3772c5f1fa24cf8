"""Analytic Jacobians of the process and every measurement vs central differences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.angles import wrap
from services.estimator.ekf import Ekf, GatingConfig
from services.estimator.ekf_model import (
    ANGULAR,
    MEASUREMENTS,
    TH,
    InitialSigmas,
    ModelError,
    ProcessNoise,
    SensorMount,
    StateLayout,
    discrete_step,
    f_continuous,
    jacobian_continuous,
    measure,
    yaw_rate_noise,
)

RNG = np.random.default_rng(7)
DIMS = [6, 7, 8, 9]  # base, + gyro bias, + GNSS bias, both
MOUNTS = {
    "gnss": SensorMount("ant", (-0.5, 0.45)),
    "heading": SensorMount("hdg", angle=0.3),
    "correvit": SensorMount("cv", (1.2, -0.1), angle=0.04),
    "wheel": SensorMount("fl", (0.9, 0.6), angle=0.2, radius=0.23),
    "yaw_rate": SensorMount("imu"),
    "lidar_odometry": SensorMount("lidar_odometry"),
    "slam_pose": SensorMount("slam_pose"),
}


def random_states(dim: int) -> list[np.ndarray]:
    out = []
    for theta in (math.pi - 1e-3, -math.pi + 1e-3, 0.7, -2.0, 3.1):
        x = RNG.normal(0.0, 3.0, dim)
        x[TH] = theta
        x[3] = RNG.uniform(-5, 25)
        out.append(x)
    return out


def numeric_jacobian(fn, x: np.ndarray, angular_rows: tuple[int, ...] = (), eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(len(x)):
        d = np.zeros(len(x))
        d[i] = eps
        diff = np.asarray(fn(x + d)) - np.asarray(fn(x - d))
        for r in angular_rows:
            diff[r] = wrap(diff[r])
        cols.append(diff / (2 * eps))
    return np.array(cols).T



def _noise(**kw: float) -> ProcessNoise:
    """ProcessNoise has no defaults (EstimatorSettings holds them): zero but what a test sets."""
    values = {"accel_density": 0.0, "q_v": 0.0, "q_r": 0.0, "q_bg": 0.0, "gnss_bias_sigma": 0.0,
              "gnss_bias_tau_s": 1.0, **kw}
    return ProcessNoise(**values)

def test_wrap_range() -> None:
    # the project's one convention, [-pi, pi) (services/common/angles.py): the heading state uses it too
    assert wrap(math.pi) == -math.pi
    assert wrap(-math.pi) == -math.pi
    assert wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap(-7.0) == pytest.approx(-7.0 + 2 * math.pi)


@pytest.mark.parametrize("dim", DIMS)
def test_continuous_jacobian(dim: int) -> None:
    acc = (0.7, -1.3)
    for x in random_states(dim):
        num = numeric_jacobian(lambda s: f_continuous(s, acc), x)
        np.testing.assert_allclose(jacobian_continuous(x), num, atol=1e-7)


@pytest.mark.parametrize("dim", DIMS)
def test_discrete_jacobian_is_exact(dim: int) -> None:
    acc, dt, decay = (0.7, -1.3), 0.02, 0.9997
    for x in random_states(dim):
        _, f = discrete_step(x, acc, dt, gnss_decay=decay)
        num = numeric_jacobian(lambda s: discrete_step(s, acc, dt, gnss_decay=decay)[0], x, angular_rows=(TH,))
        np.testing.assert_allclose(f, num, atol=1e-7)


def test_discrete_step_matches_continuous_for_small_dt() -> None:
    x = np.array([1.0, 2.0, 3.1, 12.0, -0.4, 0.6])
    acc = (0.5, 7.0)
    xn, f = discrete_step(x, acc, 1e-4)
    rate = (xn - x) / 1e-4
    rate[TH] = wrap(xn[TH] - x[TH]) / 1e-4
    np.testing.assert_allclose(rate, f_continuous(x, acc), atol=2e-3)
    np.testing.assert_allclose(f, np.eye(6) + jacobian_continuous(x) * 1e-4, atol=1e-6)


@pytest.mark.parametrize("kind", sorted(MEASUREMENTS))
@pytest.mark.parametrize("dim", DIMS)
def test_measurement_jacobians(kind: str, dim: int) -> None:
    mount = MOUNTS[kind]
    for x in random_states(dim):
        _, h = measure(kind, x, mount)
        ang = (ANGULAR[kind],) if kind in ANGULAR else ()
        num = numeric_jacobian(lambda s: measure(kind, s, mount)[0], x, angular_rows=ang)
        np.testing.assert_allclose(h, num, atol=1e-7)


def test_measurement_values() -> None:
    x = np.array([10.0, -5.0, math.pi / 2, 8.0, 0.5, 0.4])
    z, _ = measure("gnss", x, SensorMount("a", (-0.5, 0.5)))
    np.testing.assert_allclose(z, [10.0 - 0.5, -5.0 - 0.5])  # heading north: body x -> north, y -> west
    z, _ = measure("correvit", x, SensorMount("c", (1.2, 0.0)))
    np.testing.assert_allclose(z, [8.0, 0.5 + 0.4 * 1.2])
    z, _ = measure("wheel", x, SensorMount("rl", (-0.6, 0.6), radius=0.25))
    assert z[0] == pytest.approx((8.0 - 0.4 * 0.6) / 0.25)
    z, _ = measure("heading", x, SensorMount("h", angle=math.pi))
    assert z[0] == pytest.approx(-math.pi / 2)
    xb = np.append(x, 0.01)
    z, _ = measure("yaw_rate", xb, SensorMount("imu"))
    assert z[0] == pytest.approx(0.41)


def test_layouts() -> None:
    assert [(lay.dim, lay.bg, lay.gb) for lay in map(StateLayout.of_dim, DIMS)] == [
        (6, -1, -1), (7, 6, -1), (8, -1, 6), (9, 6, 7)]
    with pytest.raises(ModelError):
        StateLayout.of_dim(10)


def test_gnss_bias_is_added_and_decays() -> None:
    x = np.array([10.0, -5.0, math.pi / 2, 8.0, 0.5, 0.4, 0.01, 0.3, -0.2])  # gyro bias, then GNSS bias
    z, _ = measure("gnss", x, SensorMount("a", (-0.5, 0.5)))
    np.testing.assert_allclose(z, [10.0 - 0.5 + 0.3, -5.0 - 0.5 - 0.2])
    z, _ = measure("yaw_rate", x, SensorMount("imu"))
    assert z[0] == pytest.approx(0.41)  # the gyro bias, not the GNSS bias
    noise = _noise(gnss_bias_sigma=0.02, gnss_bias_tau_s=30.0)
    a = noise.gnss_decay(3.0)
    assert a == pytest.approx(math.exp(-0.1))
    xn, f = discrete_step(x, (0.0, 0.0), 3.0, gnss_decay=a)
    np.testing.assert_allclose(xn[7:], x[7:] * a)
    assert f[7, 7] == f[8, 8] == a and np.count_nonzero(f[7:, :7]) == 0


@pytest.mark.parametrize("dt", [0.00125, 0.1, 30.0])
def test_gnss_bias_keeps_its_stationary_sigma(dt: float) -> None:
    """A prediction of P = sigma^2 over any step leaves the GNSS bias's variance at sigma^2."""
    noise = _noise(gnss_bias_sigma=0.015, gnss_bias_tau_s=60.0)
    dim = 8
    half = noise.half_q(dim, dt)
    a = noise.gnss_decay(dt)
    p = a * a * (0.015**2 + half[6]) + half[6]
    assert p == pytest.approx(0.015**2, rel=1e-12)
    assert noise.diagonal(dim)[6] == pytest.approx(2 * 0.015**2 / 60.0)
    cov = InitialSigmas().covariance(9, gnss_bias=0.015)
    np.testing.assert_allclose(np.diag(cov)[7:], [0.015**2] * 2)


def test_bad_model_input() -> None:
    x = np.zeros(6)
    with pytest.raises(ModelError):
        measure("lidar", x, SensorMount("l"))
    with pytest.raises(ModelError):
        measure("wheel", x, SensorMount("w", (1.0, 0.5)))  # no radius
    with pytest.raises(ModelError):
        SensorMount.coerce({"p": (1.0,)}, "gnss")


def test_initial_covariance() -> None:
    p = InitialSigmas(p=0.5, theta=0.1, v=2.0, r=0.3, bg=0.01).covariance(7)
    np.testing.assert_allclose(np.diag(p), [0.25, 0.25, 0.01, 4.0, 4.0, 0.09, 1e-4])
    assert np.count_nonzero(p - np.diag(np.diag(p))) == 0


def test_yaw_noise_moves_heading_only_with_the_yaw_rate() -> None:
    """Constant yaw acceleration over a gyro interval: with r known at both ends theta gains no variance (a
    white continuous n_r would add q_r dt^3 / 12, ~20x the gyro's angle random walk at q_r = 0.5)."""
    dt, q_r = 1.25e-3, 0.5
    x = np.array([0.0, 0.0, 0.3, 12.0, 0.4, 0.8])
    q = yaw_rate_noise(6, dt, q_r)
    g = np.sqrt(q_r * dt) * np.array([0, 0, dt / 2, 0, 0, 1])
    np.testing.assert_allclose(q, np.multiply.outer(g, g), rtol=1e-12, atol=0)
    ekf = Ekf(_noise(q_r=q_r), GatingConfig(probability=0.9999, readmit_after=10), gyro_bias=False, max_dt_s=0.01,
              gnss_bias=False)
    ekf.reset(x, np.zeros((6, 6)))
    ekf.predict(dt, (0.0, 0.0), yaw_noise_s=dt)
    assert ekf.P[5, 5] == pytest.approx(q_r * dt)
    ekf.update("yaw_rate", np.array([ekf.x[5] + 0.01]), np.array([[1e-14]]), SensorMount("imu"))
    assert ekf.P[2, 2] < 1e-18  # the exact gyro sample pinned the heading too
    assert ekf.x[2] - (0.3 + 0.8 * dt) == pytest.approx(0.01 * dt / 2)  # the trapezoid's half step
