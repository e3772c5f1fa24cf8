"""Unit behaviour: geometry, association, map matching, measurement conversion, state buffer, core input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas import Header, decode, encode, keys
from schemas.messages import FROZEN_MAP_FRAME, Cones, VehicleState
from services.slam.association import associate, mahalanobis2, match_to_map, predicted_measurements
from services.slam.config import SlamConfig, SlamError
from services.slam.core import SlamCore, odometry_noise
from services.slam.geometry import between, compose, rigid_fit, rot, to_body, to_world
from services.slam.graph import bearing_range
from services.slam.localisation import Localiser
from services.slam.map_io import truth_map
from services.slam.mapping import Mapper, Scan, colour_vote, voted_colour


def test_compose_between_inverse_and_points():
    a, b = np.array([1.0, -2.0, 2.5]), np.array([0.4, 0.3, -0.7])
    np.testing.assert_allclose(between(a, compose(a, b)), b, atol=1e-12)
    p = np.array([[3.0, 1.0], [-2.0, 5.0]])
    np.testing.assert_allclose(to_body(a, to_world(a, p)), p, atol=1e-12)
    np.testing.assert_allclose(to_world(np.array([0, 0, math.pi / 2]), np.array([[1.0, 0.0]])), [[0.0, 1.0]],
                               atol=1e-12)


def test_rigid_fit_recovers_transform():
    rng = np.random.default_rng(1)
    src = rng.uniform(-20, 20, (30, 2))
    r, t = rot(0.3), np.array([2.0, -1.0])
    r_est, t_est = rigid_fit(src, src @ r.T + t)
    np.testing.assert_allclose(r_est, r, atol=1e-12)
    np.testing.assert_allclose(t_est, t, atol=1e-12)


def test_mahalanobis_matches_explicit_and_assignment_is_one_to_one():
    det = np.array([[0.0, 0.0], [1.0, 0.0]])
    dcov = np.array([np.diag([0.04, 0.01])] * 2)
    lm = np.array([[0.1, 0.1], [0.9, 0.0], [5.0, 5.0]])
    lcov = np.array([np.diag([0.01, 0.01])] * 3)
    m = mahalanobis2(det, dcov, lm, lcov)
    d = lm[0] - det[0]
    assert m[0, 0] == pytest.approx(d @ np.linalg.inv(dcov[0] + lcov[0]) @ d)
    assert associate(m, 9.0) == [(0, 0), (1, 1)]
    # two detections wanting the same landmark: only one gets it
    assert associate(np.array([[1.0, 50.0], [2.0, 60.0]]), 9.0) == [(0, 0)]
    assert associate(np.zeros((0, 3)), 9.0) == []


def test_bearing_range_covariance_first_order():
    xy, cov = np.array([8.0, 6.0]), np.diag([0.01, 0.04])
    b, r, c = bearing_range(xy, cov)
    assert (b, r) == (pytest.approx(math.atan2(6, 8)), pytest.approx(10.0))
    rng = np.random.default_rng(0)
    s = rng.multivariate_normal(xy, cov, 200_000)
    br = np.c_[np.arctan2(s[:, 1], s[:, 0]), np.hypot(s[:, 0], s[:, 1])]
    np.testing.assert_allclose(np.cov(br.T), c, rtol=0.03, atol=1e-6)


def test_predicted_measurement_jacobian_numerically():
    pose, lm = np.array([1.0, 2.0, 0.4]), np.array([[6.0, 4.0]])
    h, _, jac = predicted_measurements(pose, np.zeros((3, 3)), lm, np.zeros((1, 2, 2)))
    eps = 1e-6
    for i in range(3):
        p = pose.copy()
        p[i] += eps
        hp, _, _ = predicted_measurements(p, np.zeros((3, 3)), lm, np.zeros((1, 2, 2)))
        np.testing.assert_allclose((hp - h)[0] / eps, jac[0, :, i], atol=1e-5)


def _patch(n: int = 25, seed: int = 2) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xy = np.c_[np.repeat(np.arange(0, 4 * n // 2, 4.0), 2)[:n], np.tile([-1.5, 1.5], n)[:n]]
    return xy + rng.normal(0, 0.02, xy.shape), np.tile([1, 2], n)[:n].astype(np.uint8)


def test_map_match_recovers_drift_larger_than_the_cone_spacing():
    lm, col = _patch()
    r, t = rot(math.radians(2.0)), np.array([1.2, 2.1])  # the drifted view of the same cones
    det = (lm - t) @ r  # r^T (lm - t)
    m = match_to_map(det, col, lm, col, search_m=3.0)
    assert m is not None and len(m.pairs) == len(lm)
    assert m.angle == pytest.approx(math.radians(2.0), abs=1e-9)
    np.testing.assert_allclose(m.t, t, atol=1e-9)
    assert match_to_map(np.random.default_rng(5).uniform(-30, 30, (20, 2)), col[:20], lm, col, 3.0) is None


def test_colour_vote_ignores_unknown_and_takes_majority():
    v = np.zeros(5)
    for c, p in [(1, 0.9), (0, 0.0), (2, 0.6), (1, 0.9), (0, 0.0), (0, 0.0)]:
        colour_vote(v, c, p)
    assert voted_colour(v) == 1
    assert voted_colour(np.zeros(5)) == 0


def test_odometry_noise_grows_with_motion():
    cfg = SlamConfig()
    small = odometry_noise(cfg, np.array([0.1, 0, 0]), 0.1, np.zeros((6, 6)))
    big = odometry_noise(cfg, np.array([1.5, 0, 0.2]), 0.1, np.zeros((6, 6)))
    assert (np.diag(big) > np.diag(small)).all()
    with_vel = odometry_noise(cfg, np.array([1.5, 0, 0.2]), 0.1, np.eye(6) * 0.01)
    np.testing.assert_allclose(np.diag(with_vel - big), 0.1**2 * 0.01)


def _scan(stamp: int, pose: np.ndarray, world: np.ndarray, colour: np.ndarray) -> Scan:
    xy = to_body(pose, world)
    n = len(xy)
    return Scan(stamp, xy, np.tile(np.eye(2) * 0.03**2, (n, 1, 1)), colour, np.full(n, 0.9))


def test_tentative_landmarks_need_repeated_sightings():
    lm, col = _patch(12)
    mapper = Mapper(SlamConfig())
    pose = np.array([-5.0, 0.0, 0.0])
    ghost = np.array([[10.0, 6.0]])
    mapper.start(pose, np.eye(3) * 1e-4, _scan(0, pose, np.vstack([lm, ghost]), np.r_[col, 1]))
    assert mapper.graph.n_landmarks == 0 and len(mapper.tentatives) == len(lm) + 1
    for k in range(1, 12):
        mapper.step(np.array([0.5, 0.0, 0.0]), np.eye(3) * 1e-4, _scan(k, pose + np.array([0.5 * k, 0, 0]), lm, col))
    assert mapper.graph.n_landmarks == len(lm)  # every cone seen 12 times, the ghost once
    assert mapper.events["pruned"] == 1
    np.testing.assert_allclose(mapper.graph.landmarks(), lm, atol=0.02)
    np.testing.assert_array_equal(mapper.lm.colours(), col)


def test_localiser_corrects_a_wrong_prior_and_ignores_far_map_parts():
    lm, col = _patch(20)
    far = lm + np.array([5000.0, 0.0])  # a copy of the track far away changes nothing
    cfg = SlamConfig()
    true = np.array([10.0, 0.2, 0.05])
    results = []
    for m in (truth_map(lm, col), truth_map(np.vstack([lm, far]), np.r_[col, col])):
        loc = Localiser(m, cfg)
        loc.reset(true + np.array([0.3, -0.2, 0.02]), np.diag([0.3**2, 0.3**2, 0.03**2]))
        loc.update(_scan(0, true, lm[np.abs(lm[:, 0] - 18) < 10], col[np.abs(lm[:, 0] - 18) < 10]))
        results.append(loc.pose)
    np.testing.assert_allclose(results[0], true, atol=0.02)
    np.testing.assert_allclose(results[0], results[1], atol=1e-12)
    with pytest.raises(SlamError):
        Localiser(truth_map(lm[:2], col[:2]), cfg)


def _state(stamp: int, x: float = 0.0, vx: float = 0.0) -> VehicleState:
    return VehicleState(header=Header(stamp), x=np.array([x, 0, 0, vx, 0, 0.0]), cov=np.eye(6) * 0.01, flags=0,
                        newest_age_ns=0, accel=np.zeros(2))


def _cones(stamp: int, xy: list[list[float]], cov: np.ndarray | None = None) -> Cones:
    n = len(xy)
    return Cones(header=Header(stamp), xy=np.array(xy, float).reshape(n, 2),
                 cov=np.tile(np.eye(2) * 0.01, (n, 1, 1)) if cov is None else cov,
                 colour=np.ones(n, np.uint8), colour_confidence=np.full(n, 0.9, np.float32),
                 points=np.full(n, 10, np.uint16))


def test_core_rejects_bad_input_and_counts_it():
    core = SlamCore()
    assert not core.handle(keys.CONES.key(), _cones(100, [[5.0, 1.0]]))  # no state yet: the scan waits
    assert len(core.align) == 1 and core.counts["rejected"] == 0
    assert not core.handle(keys.CONES.key(), _cones(100, [[5.0, 1.0]], cov=np.zeros((2, 2, 2))))  # shapes disagree
    assert core.counts["rejected.bad_cones"] == 1
    nan_state = VehicleState(header=Header(50), x=np.full(6, np.nan), cov=np.eye(6), flags=0, newest_age_ns=0,
                             accel=np.zeros(2))
    core.handle(keys.STATE.key(), nan_state)
    assert core.counts["rejected.state_not_finite"] == 1
    assert not core.handle(keys.STATE.key(), _state(90))  # older than the scan: it still waits
    degenerate = _cones(100, [[5.0, 1.0], [np.nan, 0.0]], cov=np.zeros((2, 2, 2)))
    assert not core.handle(keys.CONES.key(), degenerate)
    assert core.counts["dropped_detections"] == 2
    out = core.handle(keys.STATE.key(), _state(110))  # covers both waiting scans: released in order
    assert [k for k, _ in out] == [keys.SLAM_POSE.key()] * 2
    assert core.counts["rejected"] == 2 and len(core.align) == 0


def test_core_waits_for_a_late_state_and_gives_the_same_pose_as_an_early_one():
    """The scan's pose is the state interpolated at its stamp, whether the state came before or after it."""
    poses = []
    for state_first in (True, False):
        core = SlamCore()
        core.handle(keys.STATE.key(), _state(0, x=0.0, vx=10.0))
        msgs = [(keys.STATE.key(), _state(200_000_000, x=2.0, vx=10.0)),
                (keys.CONES.key(), _cones(150_000_000, [[5.0, 1.0], [6.0, -1.5]]))]
        out = [o for k, msg in (msgs if state_first else msgs[::-1]) for o in core.handle(k, msg)]
        assert [k for k, _ in out] == [keys.SLAM_POSE.key()]
        poses.append(out[0][1].pose)
    np.testing.assert_allclose(poses[0], [1.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(poses[0], poses[1])


def test_core_rejects_a_scan_whose_state_never_comes():
    core = SlamCore(SlamConfig(align_max_wait_s=0.5))
    core.handle(keys.STATE.key(), _state(0))
    assert not core.handle(keys.CONES.key(), _cones(100_000_000, [[5.0, 1.0]]))
    assert not core.handle(keys.CONES.key(), _cones(700_000_000, [[5.0, 1.0]]))  # 0.6 s later: expired
    assert core.counts["rejected.wait_expired"] == 1 and len(core.align) == 1
    out = core.close()  # end of input: the last one is given up too, the map still written
    assert core.counts["rejected.end_of_input"] == 1
    assert [k for k, _ in out] == []  # no scan was ever processed: nothing to write


def test_config_table_validation():
    from services.runtime.carconfig import ConfigError, load

    cfg = SlamConfig.from_config(load(None, {"services.slam.gate_chi2": 9, "services.slam.map_file": "x.json"}))
    assert cfg.gate_chi2 == 9.0 and isinstance(cfg.gate_chi2, float) and cfg.map_file == "x.json"
    for key, bad in (("nope", 1), ("gate_chi2", "high"), ("confirm_sightings", 2.5), ("max_range_m", -1.0)):
        with pytest.raises(ConfigError, match=f"services.slam[.:].*{key}"):
            SlamConfig.from_config(load(None, {f"services.slam.{key}": bad}))


def test_one_blas_thread_restores_the_thread_count():
    from services.slam import blas

    controls = blas._controls()
    before = [get() for _, get in controls]
    with blas.one_blas_thread():
        assert all(get() == 1 for _, get in controls)
        np.linalg.cholesky(np.eye(50) * 2.0)
    assert [get() for _, get in controls] == before


def test_pose_frame_says_whether_it_is_on_a_frozen_map():
    """The estimator fuses SLAM's pose only on a fixed map (services/estimator/map_frame.py): the frame says so."""
    lm, col = _patch(20)
    for core, frame in ((SlamCore(), "enu"), (SlamCore(cone_map=truth_map(lm, col)), FROZEN_MAP_FRAME)):
        core.handle(keys.STATE.key(), _state(0, x=0.0, vx=10.0))
        core.handle(keys.CONES.key(), _cones(150_000_000, [[5.0, 1.0], [6.0, -1.5]]))
        out = core.handle(keys.STATE.key(), _state(200_000_000, x=2.0, vx=10.0))
        pose = decode(keys.SLAM_POSE.key(), encode(out[0][1], keys.SLAM_POSE.key()))
        assert pose.header.frame == frame
