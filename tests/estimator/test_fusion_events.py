"""Event handling of the fusion core: arrival order, rewind, rejections, queries, initialisation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.bench.estimator_drive import ANTENNAS, HEADING, NS, T0_NS, DriveSpec, feed, filter_config, make_drive
from services.estimator.ekf_model import SensorMount
from services.estimator.fusion import FusionConfig, FusionCore, FusionError

BASE = filter_config(DriveSpec())  # the lower layers take no defaults (EstimatorSettings has them)


def _with(q_r: float, **kw: object) -> FusionConfig:
    return dataclasses.replace(BASE, noise=dataclasses.replace(BASE.noise, q_r=q_r), **kw)

MS = 1_000_000


@pytest.fixture(scope="module")
def short_drive():
    spec = DriveSpec(duration_s=4.0, seed=5)
    return make_drive(spec), filter_config(spec)


def run_collect(events, config, query_every: int = 0) -> tuple[FusionCore, list]:
    """Feed all events; with query_every, ask for the estimate that often (forcing rewinds later)."""
    finals: list = []
    core = FusionCore(config, on_final=lambda s, k, x, p: finals.append((s, k, x, p)))
    for i, e in enumerate(events):
        feed(core, e)
        if query_every and i % query_every == 0 and core.initialised:
            core.estimate()
    core.finalise()
    return core, finals


def test_shuffled_within_50ms_equals_ordered(short_drive) -> None:
    drive, cfg = short_drive
    ordered_core, ordered = run_collect(drive.events, cfg)
    rng = np.random.default_rng(11)
    arrival = [e[1] + int(rng.uniform(0, 50 * MS)) for e in drive.events]
    shuffled_events = [drive.events[i] for i in np.argsort(arrival, kind="stable")]
    assert shuffled_events != drive.events
    shuffled_core, shuffled = run_collect(shuffled_events, cfg, query_every=5)
    assert len(ordered) == len(shuffled) > 4000
    for (s0, k0, x0, p0), (s1, k1, x1, p1) in zip(ordered, shuffled, strict=True):
        assert (s0, k0) == (s1, k1)
        np.testing.assert_allclose(x1, x0, rtol=0, atol=1e-9)
        np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-9)
    assert ordered_core.counters() == shuffled_core.counters()


def test_late_measurement_applied_at_its_time(short_drive) -> None:
    """A GNSS fix held back by 200 ms lands where it belongs: the same result as in order."""
    drive, cfg = short_drive
    gnss = [i for i, e in enumerate(drive.events) if e[0] == "gnss" and e[1] > T0_NS + 2 * NS]
    i = gnss[0]
    delayed = drive.events[:i] + drive.events[i + 1:]
    late_at = next(j for j, e in enumerate(delayed) if e[1] > drive.events[i][1] + 200 * MS)
    delayed.insert(late_at, drive.events[i])
    a, _ = run_collect(drive.events, cfg)
    b, _ = run_collect(delayed, cfg)
    np.testing.assert_allclose(b.estimate().x, a.estimate().x, atol=1e-9)
    c = FusionCore(cfg)
    for e in delayed[:late_at]:
        feed(c, e)
    without = c.estimate().x
    feed(c, drive.events[i])
    assert not np.allclose(c.estimate().x, without, atol=1e-7)  # it changed the present estimate


def test_rejections_are_counted_and_harmless(short_drive) -> None:
    drive, cfg = short_drive
    core = FusionCore(cfg)
    for e in drive.events:
        feed(core, e)
    ref = core.estimate()
    newest = drive.events[-1][1]
    ant = ANTENNAS[0]
    z = drive.events[-1]
    last_gnss = next(e for e in reversed(drive.events) if e[0] == "gnss")
    assert not core.add_measurement(*last_gnss)  # exact duplicate
    assert not core.add_measurement("gnss", newest - 600 * MS, [0.0, 0.0], 0.01, ant)  # older than window
    assert not core.add_measurement("gnss", newest, [math.nan, 0.0], 0.01, ant)
    assert not core.add_measurement("gnss", newest, [1.0, 2.0], [0.01, math.inf], ant)
    assert not core.add_imu(newest + 1, (math.inf, 0.0), 0.0)
    assert not core.add_measurement("heading", newest + 5 * NS, [0.1], 1e-4, HEADING)  # far future
    assert not core.add_imu(z[1], z[2], z[3])  # duplicate IMU sample
    c = core.counters()
    assert c["gnss"]["duplicates"] == 1 and c["gnss"]["late_rejected"] == 1 and c["gnss"]["invalid"] == 2
    assert c["imu"]["invalid"] == 1 and c["imu"]["duplicates"] == 1
    assert c["heading"]["future_rejected"] == 1
    after = core.estimate()
    assert after.stamp_ns == ref.stamp_ns
    np.testing.assert_array_equal(after.x, ref.x)
    np.testing.assert_array_equal(after.P, ref.P)


def test_malformed_input_raises() -> None:
    core = FusionCore(BASE)
    with pytest.raises(FusionError):
        core.add_measurement("lidar", 1, [0.0], 1.0)
    with pytest.raises(FusionError):
        core.add_measurement("gnss", 1, [0.0, 1.0, 2.0], 1.0)
    with pytest.raises(FusionError):
        core.add_measurement("gnss", 1.5, [0.0, 1.0], 1.0)  # type: ignore[arg-type]
    with pytest.raises(FusionError):
        core.add_measurement("gnss", 1, [0.0, 1.0], np.eye(3))
    with pytest.raises(FusionError):
        core.add_measurement("wheel", 1, [3.0], 0.1, SensorMount("fl", (0.9, 0.6)))
    with pytest.raises(FusionError):
        core.add_imu(1, (0.0,), 0.0)
    with pytest.raises(FusionError):
        core.estimate()  # not initialised


def test_initialise_from_gnss_and_heading() -> None:
    core = FusionCore(BASE)
    t = T0_NS
    core.add_imu(t, (0.0, 0.0), 0.1)
    core.add_measurement("correvit", t, [5.0, 0.0], 1e-3, {"name": "cv", "p": (1.2, 0.0)})
    assert not core.initialised
    theta = 2.5
    core.add_measurement("heading", t + 2 * MS, [theta + 0.05], 1e-4, HEADING)
    core.add_measurement("gnss", t + 2 * MS, [100.0, 50.0], 1e-4, ANTENNAS[0])
    est = core.estimate()
    c, s = math.cos(theta), math.sin(theta)
    sx, sy = ANTENNAS[0].p
    np.testing.assert_allclose(est.x[:3], [100.0 - (c * sx - s * sy), 50.0 - (s * sx + c * sy), theta])
    assert est.x[5] == pytest.approx(0.1)
    assert est.stamp_ns == t + 2 * MS
    cnt = core.counters()
    assert cnt["correvit"]["pre_init"] == 1 and cnt["gnss"]["accepted"] == 1


def test_initialise_without_heading_uses_wide_heading_sigma() -> None:
    cfg = BASE
    core = FusionCore(cfg)
    core.add_measurement("gnss", T0_NS, [1.0, 2.0], 1e-4, ANTENNAS[1])
    est = core.estimate()
    assert est.P[2, 2] == pytest.approx(cfg.initial.theta_unknown**2)
    assert est.P[0, 0] > 0.5  # lever arm direction unknown


def _gyro_only(cfg: FusionConfig, seconds: float, imu_rate: float = 800.0) -> FusionCore:
    """Initialised at T0 (GNSS + heading), then IMU samples only (no heading or position updates)."""
    core = FusionCore(cfg)
    core.add_measurement("heading", T0_NS, [0.2], 1e-6, HEADING)
    core.add_measurement("gnss", T0_NS, [1.0, 2.0], 1e-4, ANTENNAS[0])
    for k in range(1, int(seconds * imu_rate) + 1):
        core.add_imu(T0_NS + round(k * NS / imu_rate), (0.0, 0.0), 0.3)
    return core


def test_heading_diffuses_at_the_gyros_angle_random_walk() -> None:
    """Without heading updates P_theta grows by the gyro's white noise integrated (sigma^2 / rate per second)
    however large q_r is: the yaw-rate noise enters per gyro interval (ekf_model docstring)."""
    sigma = 1.7e-3  # rad/s per sample at 800 Hz
    cfg = _with(0.5, gyro_sigma=sigma)
    p1 = _gyro_only(cfg, 1.0).estimate().P[2, 2]
    p2 = _gyro_only(cfg, 2.0).estimate().P[2, 2]
    assert p2 - p1 == pytest.approx(sigma**2 / 800.0, rel=0.1)


def test_yaw_rate_noise_accumulates_without_the_imu() -> None:
    """An IMU outage: the yaw rate's variance keeps growing at q_r (other events add the noise)."""
    cfg = _with(0.5)
    core = _gyro_only(cfg, 0.1)
    p0 = core.estimate().P[5, 5]
    t = T0_NS + NS // 10
    for k in range(1, 21):  # 0.2 s of (uninformative) Correvit only
        core.add_measurement("correvit", t + k * 10 * MS, [0.0, 0.0], 1e6, {"name": "cv", "p": (1.2, 0.0)})
    assert core.estimate().P[5, 5] - p0 == pytest.approx(0.5 * 0.2, rel=0.05)


def test_state_at_and_staleness(short_drive) -> None:
    drive, cfg = short_drive
    core = FusionCore(cfg)
    for e in drive.events:
        feed(core, e)
    est = core.estimate()
    ahead = core.state_at(est.stamp_ns + 100 * MS)
    assert core.estimate().stamp_ns == est.stamp_ns  # unchanged
    np.testing.assert_array_equal(core.estimate().x, est.x)
    c, s = math.cos(est.x[2]), math.sin(est.x[2])
    moved = ahead.x[:2] - est.x[:2]
    assert np.hypot(*moved) == pytest.approx(0.1 * np.hypot(est.x[3], est.x[4]), rel=0.05)
    assert moved @ np.array([c, s]) > 0.9  # forward
    assert np.trace(ahead.P) > np.trace(est.P)
    past = core.state_at(est.stamp_ns - 100 * MS)
    truth = drive.truth_at(est.stamp_ns - 100 * MS)
    assert np.hypot(*(past.x[:2] - truth[:2])) < 0.05
    with pytest.raises(FusionError):
        core.state_at(est.stamp_ns - 3 * NS)
    now = drive.events[-1][1]
    timeouts = {"gnss_left": 0.2, "correvit": 0.05, "lidar": 1.0}
    assert core.stale_sensors(now, timeouts) == ["lidar"]
    assert core.stale_sensors(now + 300 * MS, timeouts) == ["correvit", "gnss_left", "lidar"]
    assert core.last_stamps()["imu"] == now
