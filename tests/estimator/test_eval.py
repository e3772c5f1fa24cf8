"""`fsd eval` figures on synthetic recordings with truth: estimator vs raw GNSS, INS and the smoother."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from schemas import decode, encode, keys
from schemas.messages import EnuReference
from services.bench.estimator_drive import DriveSpec, make_drive
from services.bench.estimator_records import GEOMETRY, INS_YAW_ERR, ORIGIN, settings_for, to_records
from services.common.geodesy import EnuFrame
from services.common.record import Record
from services.estimator.core import EstimatorCore
from services.estimator.eval import EvalError, evaluate, format_table, public
from services.estimator.eval_plots import write_plots
from services.pipeline.cli import register
from services.recorder.mcap_io import McapSink, read_records
from services.runtime import harness

KEYS = ("position_rmse_m", "position_max_m", "heading_rmse_deg", "vx_rmse_mps", "vy_rmse_mps", "yaw_rate_rmse_dps",
        "nees_mean")


@pytest.fixture(scope="module")
def nominal():
    """30 s; scored from 12 s on, when the causal filter's long memory (RTK fixes, a good Correvit) is full."""
    spec = DriveSpec(duration_s=30.0, t_circle_s=12.0)
    records = to_records(make_drive(spec))
    rep = evaluate(records, core=EstimatorCore(settings_for(spec), GEOMETRY), settle_s=12.0, keep_series=True)
    return spec, records, rep


def test_report_keys(nominal) -> None:
    _, _, rep = nominal
    est = rep["estimator"]
    assert rep["source"] == "core" and rep["frames"] == "converted"
    for k in KEYS:
        assert math.isfinite(est[k]), k
    assert est["messages"]["imu"]["received"] == 24001 and est["messages"]["gnss1"]["seen_by_core"] == 300
    assert est["messages"]["fusion"]["gnss.accepted"] == 600
    sm = rep["baselines"]["smoother"]
    assert all(k in sm for k in KEYS)
    raw = rep["baselines"]["gnss_raw"]
    assert "position_rmse_m" in raw and "heading_rmse_deg" in raw and "vx_rmse_mps" not in raw
    assert "yaw_rate_rmse_dps" not in rep["baselines"]["ins_solution"]
    json.dumps(public(rep))  # JSON-ready
    table = format_table(rep)
    assert "position RMSE [m]" in table and "smoother" in table


def test_better_than_raw_gnss_and_near_the_smoother(nominal) -> None:
    _, _, rep = nominal
    est, raw, sm = rep["estimator"], rep["baselines"]["gnss_raw"], rep["baselines"]["smoother"]
    # raw: the 2 cm and 5 cm antennas averaged, heading 0.3 deg
    assert 0.02 < raw["position_rmse_m"] < 0.04 and 0.25 < raw["heading_rmse_deg"] < 0.35
    assert est["position_rmse_m"] < 0.3 * raw["position_rmse_m"]
    assert est["heading_rmse_deg"] < 0.1 * raw["heading_rmse_deg"]
    assert sm["position_rmse_m"] < est["position_rmse_m"] <= 1.5 * sm["position_rmse_m"]
    assert sm["heading_rmse_deg"] < est["heading_rmse_deg"] <= 1.8 * sm["heading_rmse_deg"]
    assert est["vx_rmse_mps"] < 0.005 and est["yaw_rate_rmse_dps"] < 0.5


def test_heading_within_the_models_bound(nominal) -> None:
    """heading_bound_ratio = sqrt(mean P_theta filter / smoother) over the scored samples, in the JSON and the
    table; the heading RMSE within 1.1x of the smoother's times it."""
    _, _, rep = nominal
    est, sm = rep["estimator"], rep["baselines"]["smoother"]
    ser = rep["_series"]
    var = [np.mean(np.square(ser[n]["sigma3"][:, 2] / 3.0)) for n in ("estimator", "smoother")]
    assert est["heading_bound_ratio"] == pytest.approx(math.sqrt(var[0] / var[1]), rel=1e-12)
    assert 1.2 < est["heading_bound_ratio"] < 2.0  # the filter's P_theta above the smoother's
    assert est["heading_rmse_deg"] <= 1.1 * sm["heading_rmse_deg"] * est["heading_bound_ratio"]
    assert "heading_bound_ratio" in json.loads(json.dumps(public(rep)))["estimator"]
    table = format_table(rep)
    assert "heading bound (x smoother)" in table and ": met" in table


def test_ins_baseline_frames(nominal) -> None:
    """The recording's INS solution is truth + 0.1 m east and a 0.5 deg yaw error in VectorNav convention."""
    _, _, rep = nominal
    ins = rep["baselines"]["ins_solution"]
    assert ins["position_rmse_m"] == pytest.approx(0.1, abs=1e-6)
    assert ins["heading_rmse_deg"] == pytest.approx(math.degrees(INS_YAW_ERR), abs=1e-6)
    # body velocity turned with the wrong heading: v_y off by about |v| sin(0.5 deg)
    assert ins["vy_rmse_mps"] == pytest.approx(10.0 * math.sin(INS_YAW_ERR), rel=0.1)


def test_nees_consistent() -> None:
    """Mean NEES (6 dof) over 3 short drives (one run's errors are correlated over seconds)."""
    nees = []
    for seed in (10, 11, 12):
        spec = DriveSpec(seed=seed, duration_s=10.0, t_circle_s=4.0)
        rep = evaluate(to_records(make_drive(spec)), core=EstimatorCore(settings_for(spec), GEOMETRY),
                       smoother=False)
        nees.append(rep["estimator"]["nees_mean"])
        assert "heading_bound_ratio" not in rep["estimator"]  # no smoother, no bound
    assert 0.7 * 6 <= float(np.mean(nees)) <= 1.3 * 6, nees


def _moved_truth(records: list[Record], east: float, north: float) -> list[Record]:
    """The same drive with the simulator's world origin elsewhere: truth re-expressed in that frame."""
    est = EnuFrame(*ORIGIN)
    lat, lon, alt = est.to_lla(east, north, 0.0)
    world = EnuFrame(float(lat), float(lon), float(alt))
    out = []
    for r in records:
        if r.key == keys.TRUTH_ORIGIN.key():
            m = EnuReference(lat=world.lat0, lon=world.lon0, alt=world.alt0, ecef=world.origin_ecef.copy())
            m.header = decode(r.key, r.payload).header
            r = Record(r.key, encode(m, r.key), r.stamp, r.log_time)
        elif r.key == keys.TRUTH_STATE.key():
            m = decode(r.key, r.payload)
            x, y, th = m.pose
            p = world.ecef_to_enu(est.enu_to_ecef([x, y, 0.0]))
            q = world.ecef_to_enu(est.enu_to_ecef([x + math.cos(th), y + math.sin(th), 0.0]))
            m.pose = np.array([p[0], p[1], math.atan2(q[1] - p[1], q[0] - p[0])])
            r = Record(r.key, encode(m, r.key), r.stamp, r.log_time)
        out.append(r)
    return out


@pytest.fixture(scope="module")
def short():
    spec = DriveSpec(duration_s=6.0, t_circle_s=3.0, seed=4)
    return spec, to_records(make_drive(spec))


def test_truth_origin_elsewhere_gives_the_same_figures(short) -> None:
    spec, records = short
    a = evaluate(records, core=EstimatorCore(settings_for(spec), GEOMETRY), smoother=False)["estimator"]
    moved = _moved_truth(records, 3000.0, -2000.0)
    b = evaluate(moved, core=EstimatorCore(settings_for(spec), GEOMETRY), smoother=False)["estimator"]
    # the test builds its world truth at z = 0 of the p_ref plane, eval takes z = 0 of the world plane: 1 m
    # apart 3.6 km away, which moves points by 3.6e3 / 6.4e6 m
    assert a["position_rmse_m"] == pytest.approx(b["position_rmse_m"], abs=1e-3)
    assert a["heading_rmse_deg"] == pytest.approx(b["heading_rmse_deg"], abs=1e-3)
    assert a["position_rmse_m"] < 0.02
    ignoring = [r for r in moved if r.key != keys.TRUTH_ORIGIN.key()]  # frames taken as equal: 3.6 km off
    c = evaluate(ignoring, core=EstimatorCore(settings_for(spec), GEOMETRY), smoother=False)["estimator"]
    assert c["position_rmse_m"] > 3000.0


def test_recorded_states_are_scored_as_they_are(short, tmp_path) -> None:
    spec, records = short
    states = list(harness.drive(EstimatorCore(settings_for(spec), GEOMETRY), records))
    path = tmp_path / "run.mcap"
    with McapSink(path) as sink:
        sink.write_all(sorted(records + states, key=lambda r: r.log_time))
    rep = evaluate(read_records(path), core=EstimatorCore(settings_for(spec), GEOMETRY), keep_series=True)
    direct = evaluate(records, core=EstimatorCore(settings_for(spec), GEOMETRY))
    assert rep["source"] == "recording"
    for k in KEYS:
        assert rep["estimator"][k] == pytest.approx(direct["estimator"][k], rel=1e-9)
    assert "smoother" in rep["baselines"]
    paths = write_plots(rep, tmp_path / "plots")
    assert [p.name for p in paths] == ["trajectory.png", "errors.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000 for p in paths)


def test_no_truth_is_an_error(short) -> None:
    spec, records = short
    with pytest.raises(EvalError, match="truth"):
        evaluate([r for r in records if r.key != keys.TRUTH_STATE.key()],
                 core=EstimatorCore(settings_for(spec), GEOMETRY))


def test_cli_registers_eval() -> None:
    import argparse

    ap = argparse.ArgumentParser()
    register(ap.add_subparsers())
    args = ap.parse_args(["eval", "run.mcap", "--json", "r.json", "--plots", "out", "--no-smoother"])
    assert args.recording == "run.mcap" and args.json == "r.json" and args.no_smoother and args.settle == 2.0
