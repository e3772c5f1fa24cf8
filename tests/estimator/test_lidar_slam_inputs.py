"""kiss-icp's odometry and SLAM's pose in the estimator (issue #15): the conversion of a relative pose to a
velocity, the map -> enu transform, the gate, the flags, and both inputs bounding a dead-reckoning drift on a
synthetic drive. The models' Jacobians are checked with the others' (test_ekf_model.py)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from schemas import Header, decode, encode, keys
from schemas.messages import FROZEN_MAP_FRAME, LidarOdometry, Pose2D
from services.bench.estimator_drive import NS, T0_NS, DriveSpec, make_drive
from services.bench.estimator_records import GEOMETRY, settings_for, to_records
from services.common.angles import wrap
from services.common.record import Record
from services.estimator.core import STATE_KEY, EstimatorCore
from services.estimator.map_frame import MapFrame
from services.estimator.measurements import lidar_velocity
from services.estimator.service import build_core, settings_from_config
from services.estimator.settings import Inputs
from services.runtime import carconfig, harness

LIDAR_NS = 100_000_000  # 10 Hz scans
OUTAGE = (6.0, 16.0)


def _rec(key: str, msg, stamp: int) -> Record:
    return Record(key, encode(msg, key), stamp, stamp)


def numeric_jacobian(fn, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(len(x)):
        d = np.zeros(len(x))
        d[i] = eps
        hi, lo = fn(x + d), fn(x - d)
        cols.append((hi - lo) / (2 * eps))
    return np.stack(cols, axis=1)


def _arc(v: tuple[float, float], r: float, dt: float) -> np.ndarray:
    """The relative pose of a constant body velocity and yaw rate over dt (in body at the start), integrated."""
    n = 20000
    t = (np.arange(n) + 0.5) * dt / n
    th = r * t
    dx = np.sum(np.cos(th) * v[0] - np.sin(th) * v[1]) * dt / n
    dy = np.sum(np.sin(th) * v[0] + np.cos(th) * v[1]) * dt / n
    return np.array([dx, dy, r * dt])


@pytest.mark.parametrize("r", [0.0, 0.8, -2.5])
def test_relative_pose_to_velocity(r: float) -> None:
    v, dt = (14.0, -0.6), 0.1
    delta = _arc(v, r, dt)
    cov = np.diag([0.02**2, 0.01**2, 0.002**2])
    z, rz = lidar_velocity(tuple(delta), cov, dt)
    np.testing.assert_allclose(z, (*v, r), atol=1e-6)
    # the covariance is J cov J^T with J the exact Jacobian of the conversion
    jac = numeric_jacobian(lambda d: np.array(lidar_velocity(tuple(d), cov, dt)[0]), delta, 1e-7)
    np.testing.assert_allclose(rz, jac @ cov @ jac.T, rtol=1e-5, atol=1e-12)
    assert math.isclose(math.sqrt(rz[0, 0]), 0.02 / dt, rel_tol=0.01)  # 2 cm per scan: 0.2 m/s


def test_map_frame_recovers_the_transform() -> None:
    delta, t = 0.05, np.array([3.0, -2.0])
    rot = np.array([[math.cos(delta), -math.sin(delta)], [math.sin(delta), math.cos(delta)]])
    frame = MapFrame(tau_s=30.0, offset_tau_s=1.0, min_s=2.0)
    p = np.diag([1e-4, 1e-4, 1e-6] + [0.0] * 6)
    for k in range(40):
        pose = np.array([10.0 * math.cos(0.1 * k), 8.0 * math.sin(0.1 * k), 0.1 * k + 0.3])
        enu = np.append(rot @ pose[:2] + t, wrap(pose[2] + delta))
        frame.learn(T0_NS + k * LIDAR_NS, pose, np.concatenate([enu, np.zeros(6)]), p)
        assert frame.ready == (k >= 20)  # 2 s of poses at 10 Hz
    d, tt = frame.transform()
    assert math.isclose(d, delta, abs_tol=1e-12)
    np.testing.assert_allclose(tt, t, atol=1e-9)
    z, r = frame.to_enu(np.array([1.0, 2.0, 0.0]), np.diag([1e-4, 4e-4, 1e-6]))
    np.testing.assert_allclose(z[:2], rot @ [1.0, 2.0] + t, atol=1e-9)
    assert math.isclose(z[2], delta)
    assert math.isclose(r[0, 0] + r[1, 1], 5e-4)  # SLAM's covariance turned (trace kept)
    # the transform's error (the estimator's P at the last pair) is one error: R grows so that an update cannot
    # bring the pose covariance below it
    for grown in (1.5, 4.0):
        prior = grown * p[:3, :3]
        post = np.linalg.inv(np.linalg.inv(prior) + np.linalg.inv(frame.common_r(prior)))
        np.testing.assert_allclose(post, p[:3, :3], rtol=1e-6)
    assert frame.common_r(p[:3, :3])[0, 0] > 1e6  # not above p0: nothing to learn


# ---------------------------------------------------------------- the core on a synthetic drive


def _lidar_records(drive, rng, every_ns: int = LIDAR_NS, std_m: float = 0.01, std_rad: float = 0.001,
                   outlier_at: float | None = None) -> list[Record]:
    """kiss-icp's messages from the truth: the relative pose between scans in body at the first, with noise."""
    out = []
    stamps = range(T0_NS + every_ns, T0_NS + int(drive.spec.duration_s * NS) - every_ns, every_ns)
    for a, b in itertools.pairwise(stamps):
        pa, pb = drive.truth_at(a), drive.truth_at(b)
        c, s = math.cos(pa[2]), math.sin(pa[2])
        dx, dy = pb[0] - pa[0], pb[1] - pa[1]
        d = np.array([c * dx + s * dy, -s * dx + c * dy, wrap(pb[2] - pa[2])])
        d += rng.normal(0, [std_m, std_m, std_rad])
        if outlier_at is not None and abs((b - T0_NS) / NS - outlier_at) < every_ns / 2 / NS:
            d[0] += 1.0  # a 1 m registration failure: 10 m/s
        msg = LidarOdometry(header=Header(b, frame="body"), stamp_from=a, delta=d,
                            cov=np.diag([std_m**2, std_m**2, std_rad**2]))
        out.append(_rec(keys.LIDAR_ODOMETRY.key(), msg, b))
    return out


def _slam_records(drive, rng, offset=(0.4, -0.3, 0.01), std_m: float = 0.02, frozen_from_s: float = 2.0,
                  outlier_at: float = 11.0) -> list:
    """SLAM's poses at 10 Hz in a map frame off enu by `offset` (dx, dy, dtheta), frozen from frozen_from_s; the
    one at outlier_at 2 m off (a wrong association)."""
    out = []
    dx, dy, dth = offset
    c, s = math.cos(-dth), math.sin(-dth)
    for b in range(T0_NS + LIDAR_NS, T0_NS + int(drive.spec.duration_s * NS) - LIDAR_NS, LIDAR_NS):
        p = drive.truth_at(b)
        x, y = p[0] - dx, p[1] - dy
        pose = np.array([c * x - s * y, s * x + c * y, wrap(p[2] - dth)]) + rng.normal(0, [std_m, std_m, 1e-3])
        if abs((b - T0_NS) / NS - outlier_at) < 0.05:
            pose[0] += 2.0
        frame = FROZEN_MAP_FRAME if (b - T0_NS) / NS >= frozen_from_s else ""
        out.append(_rec(keys.SLAM_POSE.key(), Pose2D(header=Header(b, frame=frame), pose=pose,
                                                    cov=np.diag([std_m**2, std_m**2, 1e-6])), b))
    return out


def _without_correvit(records: list[Record]) -> list[Record]:
    """GNSS and Correvit lost together in OUTAGE (the drive itself drops the GNSS)."""
    lo, hi = T0_NS + int(OUTAGE[0] * NS), T0_NS + int(OUTAGE[1] * NS)
    return [r for r in records if not (r.key == keys.CORREVIT.key() and lo <= r.stamp < hi)]


def _run(records: list[Record], spec: DriveSpec, inputs: Inputs) -> tuple[EstimatorCore, np.ndarray, np.ndarray]:
    settings = dataclasses.replace(settings_for(spec), inputs=inputs)
    core = EstimatorCore(settings, GEOMETRY)
    recs = sorted(records, key=lambda r: r.stamp)
    states = [decode(r.key, r.payload) for r in harness.drive(core, recs) if r.key == STATE_KEY]
    return core, np.array([(m.header.stamp - T0_NS) / NS for m in states]), np.array(states, dtype=object)


def _outage_error(drive, t: np.ndarray, states: np.ndarray) -> float:
    sel = (t > OUTAGE[0]) & (t < OUTAGE[1])
    return max(float(np.hypot(*(m.x[:2] - drive.truth_at(m.header.stamp)[:2]))) for m in states[sel])


@pytest.fixture(scope="module")
def drive():
    # a noisy accelerometer (0.5 m/s^2 per sample) and no wheels: dead reckoning drifts about a metre in 10 s
    spec = DriveSpec(duration_s=18.0, gnss_outage_s=OUTAGE, seed=4, wheels=False, accel_sigma=0.5)
    d = make_drive(spec)
    rng = np.random.default_rng(11)
    base = _without_correvit(to_records(d, truth=False, ins=False))
    return spec, d, base, _lidar_records(d, rng, outlier_at=12.0), _slam_records(d, rng)


def test_flags_off_the_inputs_are_not_read(drive) -> None:
    spec, _, base, lidar, slam = drive
    off, _, states = _run(base + lidar + slam, spec, Inputs())
    _, _, states_ref = _run(base, spec, Inputs())
    # not subscribed: today's run to the bit
    assert off.handler_for(keys.LIDAR_ODOMETRY.key()) is None and off.handler_for(keys.SLAM_POSE.key()) is None
    assert "in.lidar_odometry" not in off.counts and "lidar_odometry" not in off.fusion.counters()
    np.testing.assert_array_equal(np.array([m.x for m in states]), np.array([m.x for m in states_ref]))


def test_lidar_odometry_bounds_the_drift_and_gates_the_outlier(drive) -> None:
    """GNSS and Correvit out for 10 s with no wheels: the IMU alone drifts 1.08 m; with kiss-icp's velocity (1 cm
    per scan) 0.28 m."""
    spec, d, base, lidar, _ = drive
    _, t0, s0 = _run(base, spec, Inputs())
    core, t1, s1 = _run(base + lidar, spec, Inputs(lidar_odometry=True))
    without, with_lidar = _outage_error(d, t0, s0), _outage_error(d, t1, s1)
    assert without > 0.9 and with_lidar < 0.4 * without, (without, with_lidar)
    c = core.fusion.counters()["lidar_odometry"]
    assert c["gated"] == 1 and c["accepted"] > 150, c  # the 1 m registration failure, and nothing else
    assert core.details()["fusion.lidar_odometry.gated"] == 1.0
    assert core.counts["in.lidar_odometry"] == len(lidar)


def test_slam_pose_only_while_gnss_is_lost(drive) -> None:
    """The map is 0.5 m and 0.6 deg off enu: the transform learnt while GNSS is fused carries the poses into enu,
    so the estimate does not jump to the map; during the outage the poses hold the position (0.10 m, 1.08 m
    without)."""
    spec, d, base, _, slam = drive
    _, t0, s0 = _run(base, spec, Inputs())
    core, t1, s1 = _run(base + slam, spec, Inputs(slam_pose=True))
    without, with_slam = _outage_error(d, t0, s0), _outage_error(d, t1, s1)
    assert with_slam < 0.15 < without, (without, with_slam)
    c = core.fusion.counters()["slam_pose"]
    fused = c["accepted"] + c["gated"] + c.get("readmitted", 0)
    assert 90 <= fused <= 100, c  # the 10 s outage's poses (GNSS lost from 0.5 s after its last fix)
    assert c["gated"] == 1, c  # the 2 m outlier
    assert core.counts["slam_pose_mapping"] == 19  # before the freeze: never fused
    # outside the outage the state is today's (the poses only taught the transform)
    before = t1 < OUTAGE[0]
    np.testing.assert_allclose(np.array([m.x for m in s1[before]]), np.array([m.x for m in s0[t0 < OUTAGE[0]]]))


def test_flags_from_the_car_config() -> None:
    assert settings_from_config(carconfig.load()).inputs == Inputs()  # deploy/car.toml: both off
    config = carconfig.load(overrides={"services.estimator.inputs.lidar_odometry": True})
    assert settings_from_config(config).inputs == Inputs(lidar_odometry=True)
    core = build_core(config)
    assert core.handler_for(keys.LIDAR_ODOMETRY.key()) is not None and core.handler_for(keys.SLAM_POSE.key()) is None
