"""`fsd view rec.mcap --save out.rrd`: the synthetic run through the viewer, read back with rerun's reader."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from rerun.chunk import RrdReader

from schemas.enums import ConeColour
from services.common.timebase import gps_to_unix_ns
from services.viewer.cli import main
from services.viewer.scene import CONE_RGB
from tests.viewer.conftest import BIAS, MS, T0, estimate_at, read_rrd, to_estimator, true_cones, truth_pose


def _rgb(packed: int) -> tuple[int, int, int]:
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


def _scalars(e) -> np.ndarray:
    return np.array([v[0] for v in e.columns["Scalars:scalars"]])


@pytest.fixture(scope="module")
def view(run, tmp_path_factory):
    out = tmp_path_factory.mktemp("rrd") / "out.rrd"
    assert main(["view", str(run.path), "--save", str(out)]) == 0
    return out, read_rrd(out)


def test_summary_counts_what_was_shown(run, tmp_path, capsys):
    assert main(["view", str(run.path), "--save", str(tmp_path / "o.rrd")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["rejected"] == 1 and summary["unknown_key"] == 1 and summary["no_pose"] == 0
    assert summary["records"] == 2 + 2 * run.n_states + 1 + 2 * len(run.cones_enu) + run.n_states // 50 + \
        run.n_states // 100 + 2


def test_rrd_holds_the_scene_entities(view):
    path, ents = view
    for e in ("/world", "/world/car", "/world/car/body", "/world/estimate/trail", "/world/estimate/cov",
              "/world/cones/detected", "/world/cones/map", "/world/lidar", "/world/truth/car", "/world/truth/trail",
              "/world/truth/cones", "/plots/speed/v_x", "/plots/speed/v_y", "/plots/yaw_rate/estimate",
              "/plots/slip_angle/estimate", "/plots/error/position", "/plots/error/heading",
              "/plots/rates/fsd/state", "/health/estimator/latency/p99_ms", "/log/health"):
        assert e in ents, e
    assert RrdReader(path).blueprints(), "the default layout travels with the file"


def test_car_pose_is_decimated_to_50_hz_over_the_whole_run(run, view):
    car = view[1]["/world/car"]
    expected = [gps_to_unix_ns(T0 + i * 10 * MS) for i in range(0, run.n_states, 2)]  # 100 Hz in, 50 Hz out
    assert car.stamps == expected
    assert car.stamps[0] == gps_to_unix_ns(run.first) and car.stamps[-1] == gps_to_unix_ns(run.last - 10 * MS)
    trans = np.array(car.columns["Transform3D:translation"])[:, 0]
    est = np.array([estimate_at(T0 + i * 10 * MS) for i in range(0, run.n_states, 2)])
    np.testing.assert_allclose(trans[:, :2], est[:, :2], atol=1e-3)


def test_truth_overlays_in_the_estimators_frame_from_its_first_stamp(run, view):
    ents = view[1]
    truth = ents["/world/truth/car"]
    assert truth.stamps[0] == gps_to_unix_ns(T0)  # held until p_ref arrived at 0.5 s, then shown
    trans = np.array(truth.columns["Transform3D:translation"])[:, 0, :2]
    xy = to_estimator(np.array([truth_pose(T0 + i * 10 * MS)[:2] for i in range(0, run.n_states, 2)]))
    np.testing.assert_allclose(trans, xy, atol=1e-3)
    err = _scalars(ents["/plots/error/position"])
    np.testing.assert_allclose(err, np.hypot(*BIAS), atol=1e-6)
    assert np.abs(_scalars(ents["/plots/error/heading"])).max() < 1e-5
    cones_xy, _ = true_cones()
    shown = np.array(ents["/world/truth/cones"].columns["Points3D:positions"][0])[:, :2]
    np.testing.assert_allclose(shown, to_estimator(cones_xy), atol=1e-3)


def test_detected_cones_are_placed_with_the_pose_at_their_scan(run, view):
    det = view[1]["/world/cones/detected"]
    assert len(det.stamps) == len(run.cones_enu)
    for stamp, pts, cols in zip(det.stamps, det.columns["Points3D:positions"], det.columns["Points3D:colors"],
                                strict=True):
        want = run.cones_enu[stamp - gps_to_unix_ns(0)]
        np.testing.assert_allclose(np.array(pts)[:, :2], want, atol=2e-3)
        assert {_rgb(c) for c in cols} <= {CONE_RGB[ConeColour.BLUE], CONE_RGB[ConeColour.YELLOW]}


def test_covariance_ellipse_is_three_sigma(run, view):
    cov = view[1]["/world/estimate/cov"]
    ring = np.array(cov.columns["LineStrips3D:strips"][0][0])[:, :2]
    r = np.hypot(*(ring - estimate_at(T0)[:2]).T)
    assert r.max() == pytest.approx(3 * math.sqrt(0.04), abs=1e-4)  # cov diag (0.04, 0.01) m^2
    assert r.min() == pytest.approx(3 * math.sqrt(0.01), abs=1e-4)


def test_lidar_points_are_subsampled_per_scan(run, view):
    lidar = view[1]["/world/lidar"]
    assert len(lidar.stamps) == len(run.cones_enu)  # 10 Hz scans: every one shown
    sizes = {len(p) for p in lidar.columns["Points3D:positions"]}
    assert sizes == {math.ceil(run.lidar_points / math.ceil(run.lidar_points / 4000))}


def test_speeds_rates_and_health(run, view):
    ents = view[1]
    np.testing.assert_allclose(_scalars(ents["/plots/speed/v_x"]), 10.0)
    np.testing.assert_allclose(_scalars(ents["/plots/slip_angle/estimate"]), math.atan2(0.2, 10.0))
    np.testing.assert_allclose(_scalars(ents["/plots/rates/fsd/state"]), 100.0)
    np.testing.assert_allclose(_scalars(ents["/plots/rates/fsd/perception/cones"]), 10.0)
    late = ents["/health/estimator/counts/late"]
    np.testing.assert_allclose(_scalars(late), [0, 1, 2, 3])
    assert ents["/log/health"].columns["TextLog:text"] == [["estimator: gnss gate"]]
