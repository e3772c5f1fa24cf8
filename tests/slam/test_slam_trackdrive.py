"""SLAM on the simulated trackdrive (3 laps): mapping lap, loop closure, frozen map, localisation."""

from __future__ import annotations

import numpy as np
import pytest

from schemas import decode, encode, keys
from schemas.messages import ConeMap
from services.bench.slam_drive import DriveNoise, run_core, simulate
from services.sim.track_builtin import builtin_track
from services.slam.core import SlamCore
from services.slam.eval import align_map, evaluate_slam, pose_rmse
from services.slam.graph import landmarks_of

LAPS = 3


@pytest.fixture(scope="module")
def run():
    drive = simulate(builtin_track("trackdrive"), LAPS, DriveNoise(seed=3))
    core = SlamCore()
    result = run_core(core, drive)
    report = evaluate_slam(core.current_map(), (drive.cones_xy, drive.cones_colour), result.poses,
                           drive.true_poses, result.update_s, drive.true_sightings)
    return drive, core, result, report


def test_map_accuracy_and_completeness(run):
    drive, _, _, rep = run
    assert rep["map_rmse_m"] <= 0.15
    assert rep["landmarks_missed"] == 0
    assert rep["landmarks_false"] == 0
    assert rep["landmarks_matched"] == int((drive.true_sightings >= 3).sum())
    assert rep["colour_errors"] == 0


def test_loop_closed_once_then_frozen_before_lap_two(run):
    drive, core, result, _ = run
    assert core.mapper.loops == 1
    assert core.counts["frozen"] == 1
    first_loc = int(np.argmax(result.localising))
    assert result.localising[first_loc:].all()
    # froze after one full lap, back near the start (start pose 6 m before the line, 15 m margin past closure)
    assert drive.scan_laps[first_loc] <= 1
    assert np.hypot(*(drive.true_poses[first_loc, :2] - drive.true_poses[0, :2])) < 30.0
    step = np.hypot(*np.diff(drive.true_poses[:, :2], axis=0).T)
    lap_len = step[drive.scan_laps[1:] == 1].sum()
    assert step[:first_loc].sum() > lap_len  # the whole first lap was mapped


def test_pose_better_than_state_input(run):
    drive, core, result, rep = run
    assert not np.isnan(result.poses).any()
    state = pose_rmse(drive.state_poses, drive.true_poses)  # the state's own best rigid fit: favours it
    assert rep["pose_rmse_m"] < state
    r, t, _ = align_map(core.current_map().xy, drive.cones_xy)
    later = drive.scan_laps >= 2
    err = np.hypot(*(result.poses[later, :2] @ r.T + t - drive.true_poses[later, :2]).T)
    assert np.sqrt((err**2).mean()) < 0.15 < state


def test_heading_tracks_truth_in_localisation(run):
    drive, _, result, _ = run
    sel = result.localising
    dth = np.angle(np.exp(1j * (result.poses[sel, 2] - drive.true_poses[sel, 2])))
    assert np.degrees(np.sqrt((dth**2).mean())) < 1.0


def test_published_map_is_the_frozen_map_and_encodes(run):
    drive, core, result, _ = run
    last = result.maps[-1]
    frozen = core.frozen_map
    np.testing.assert_array_equal(last.ids, frozen.ids)
    np.testing.assert_allclose(last.xy, frozen.xy)
    assert (last.sightings >= frozen.sightings).all()  # localisation keeps counting
    back = decode(keys.SLAM_MAP.key(), encode(last))
    assert isinstance(back, ConeMap)
    np.testing.assert_array_equal(back.colour, last.colour)
    eig = np.linalg.eigvalsh(frozen.cov)
    assert (eig > 0).all()  # marginal covariances from iSAM2
    # no absolute priors by default: the map hangs off its first pose, whose prior is the state's covariance
    # (DriveNoise's GNSS-like 0.3 m), and a landmark's sigma grows from there with the odometry's drift along
    # the lap (1 % scale error, 0.1 deg/s yaw-rate bias)
    sigma = np.sqrt(eig.max(axis=1))
    near = np.median(sigma[np.argsort(np.hypot(*(frozen.xy - drive.true_poses[0, :2]).T))[:10]])
    assert 0.25 < near < 0.4 and 1.5 * near < sigma.max() < 2.0, (near, sigma.max())


def test_isam2_agrees_with_batch_levenberg_marquardt(run):
    drive, core, _, rep = run
    g = core.mapper.graph
    frozen = core.frozen_map
    batch = landmarks_of(g.batch_solve(), g.n_landmarks)[frozen.ids]
    assert np.abs(batch - frozen.xy).max() < 0.05
    r, t, pairs = align_map(batch, drive.cones_xy)
    i, j = np.array(pairs).T
    batch_rmse = np.sqrt(((batch[i] @ r.T + t - drive.cones_xy[j]) ** 2).sum(1).mean())
    assert abs(batch_rmse - rep["map_rmse_m"]) < 0.005


def test_work_per_scan_is_bounded(run):
    """Issue #15, the update time without timing it: no scan runs a batch step of the whole map's marginals
    (one iSAM2 query per landmark made the freeze scan take ~1 s in `fsd eval`), and the relinearisation
    forced at a loop closure or the freeze is bounded by the configured iterations."""
    _, core, result, _ = run
    cfg = core.cfg
    work = result.work
    assert len(work) == len(result.update_s)
    assert max(w["marginals"] for w in work) <= 2  # the newest pose's covariance (again after the freeze's polish)
    assert sum(w["batch_marginals"] for w in work) == 1  # the frozen map's covariances, once, in one solve
    assert max(w["updates"] for w in work) <= 2  # the scan's own update (+ the freeze's polish)
    assert max(w["forced_relinearisations"] for w in work) <= max(cfg.freeze_iterations, 2)
    assert sum(w["forced_relinearisations"] > 0 for w in work) <= 3  # the closure (and the freeze): rare


def test_frozen_map_covariances_equal_isam2_marginals(run):
    """The frozen map's covariances from one sparse solve are iSAM2's own marginals (graph.landmark_covs)."""
    _, core, _, _ = run
    g = core.mapper.graph
    batch = g.landmark_covs()
    some = np.linspace(0, g.n_landmarks - 1, 12).astype(int)
    own = np.array([g.landmark_cov(int(j)) for j in some])
    np.testing.assert_allclose(batch[some], own, rtol=1e-6, atol=1e-12)
