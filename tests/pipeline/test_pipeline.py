"""The whole stack offline over a simulated recording: completion, determinism, no re-runs, the full report."""

from __future__ import annotations

import itertools
import json
import math
from collections import Counter

import numpy as np
import pytest

from schemas import Header, encode, keys
from schemas.messages import Health
from services.common.record import Record
from services.pipeline.offline import SERVICES, PipelineError, complete, run_pipeline
from services.pipeline.report import format_report, full_report, public
from services.recorder.mcap_io import McapSink, RecordingError
from tests.pipeline.conftest import SIM_S, eval_cli

SLAM_KEYS = {keys.SLAM_POSE.key(), keys.SLAM_MAP.key()}
LIDAR_KEYS = {keys.CONES.key(), keys.LIDAR_ODOMETRY.key(), keys.LIDAR_OBSTACLES.key(), keys.LIDAR_IMU.key()}


def _rate(recs, key: str) -> float:
    t = np.array(sorted(r.stamp for r in recs if r.key == key), dtype=np.int64)
    return (len(t) - 1) / ((t[-1] - t[0]) / 1e9)


def _fingerprint(recs) -> list[tuple]:
    return [(r.key, r.stamp, r.log_time, r.seq, r.payload) for r in recs]


def test_raw_recording_has_no_service_outputs(raw) -> None:
    assert {r.key.split("/")[1] for r in raw} == {"raw", "truth"}


def test_complete_runs_every_service_at_plausible_rates(raw, completion) -> None:
    recs = completion.records
    assert all(completion.stages[s].ran for s in SERVICES)
    assert all(completion.stages[s].counts.get("rejected", 0) == 0 for s in SERVICES)
    assert all(completion.stages[s].counts.get("handler_errors", 0) == 0 for s in SERVICES)
    n = Counter(r.key for r in recs)
    for key, nominal in ((keys.WHEELS.key(), 100.0), (keys.CORREVIT.key(), 250.0), (keys.IMU.key(), 800.0),
                         (keys.HEADING.key(), 10.0), (keys.STATE.key(), 200.0), (keys.CONES.key(), 10.0)):
        assert abs(_rate(recs, key) / nominal - 1) < 0.02, key
    for key in (keys.GNSS_FIX.key(antenna=1), keys.GNSS_FIX.key(antenna=2), keys.INS.key(), keys.ENU_REF.key(),
                keys.LIDAR_ODOMETRY.key(), keys.LIDAR_IMU.key()):
        assert n[key] > 0, key
    assert n[keys.CONES.key()] >= 0.8 * 10 * SIM_S
    # every scan after the estimator's first state gives a SLAM pose; a map every 10 scans plus the last one
    assert n[keys.SLAM_POSE.key()] >= n[keys.CONES.key()] - 3
    assert n[keys.SLAM_MAP.key()] == n[keys.SLAM_POSE.key()] // 10 + 1
    # the originals are all there, the list is in stamp order, ties in recording order, then stage order
    assert len(recs) == len(raw) + sum(sum(s.outputs.values()) for s in completion.stages.values())
    assert all(a.stamp <= b.stamp for a, b in itertools.pairwise(recs))
    order = [r.key for r in recs]
    assert order.index(keys.RAW_OUSTER_META.key()) < order.index(keys.RAW_OUSTER_IMU.key())
    assert completion.stages["lidar"].outputs[keys.LIDAR_IMU.key()] == order.count(keys.RAW_OUSTER_IMU.key())
    st = completion.stages["slam"]
    assert len(st.handle_s) == n[keys.CONES.key()] and min(st.handle_s) > 0


def test_complete_is_deterministic(raw, config, completion) -> None:
    again = complete(raw, config)
    assert _fingerprint(again) == _fingerprint(completion.records)


def test_services_whose_outputs_are_recorded_are_not_rerun(completion, config) -> None:
    # a recording of a live run whose lidar and slam outputs were lost: only those two run again
    partial = [r for r in completion.records if r.key not in LIDAR_KEYS | SLAM_KEYS]
    again = run_pipeline(partial, config)
    for s in ("gateway", "ins", "estimator"):
        assert not again.stages[s].ran and again.stages[s].reason == "outputs in the recording"
    assert again.stages["lidar"].ran and again.stages["slam"].ran
    assert again.stages["lidar"].outputs == completion.stages["lidar"].outputs
    new = [r for r in again.records if r.key in LIDAR_KEYS | SLAM_KEYS]
    old = [r for r in completion.records if r.key in LIDAR_KEYS | SLAM_KEYS]
    assert _fingerprint(new) == _fingerprint(old)
    # everything recorded: nothing runs, the records come back as they are
    done = run_pipeline(completion.records, config, progress=(lines := []).append)
    assert not any(st.ran for st in done.stages.values())
    assert _fingerprint(done.records) == _fingerprint(completion.records)
    assert len(lines) == len(SERVICES) and all("skipped" in line for line in lines)


def test_only_requested_services_run(raw, config) -> None:
    c = run_pipeline(raw, config, services=["gateway"])
    assert c.stages["gateway"].ran and not any(c.stages[s].ran for s in SERVICES[1:])
    assert c.stages["estimator"].reason == "not requested"
    with pytest.raises(PipelineError, match="unknown service"):
        run_pipeline(raw, config, services=["gateway", "planner"])


def test_full_report_has_every_section_with_sane_figures(raw, config) -> None:
    lines: list[str] = []
    rep = full_report(raw, config, progress=lines.append)
    assert len(lines) == len(SERVICES)
    assert rep["source"] == "pipeline"
    est = rep["estimator"]
    # the default receiver is the thesis's VN-300 without corrections (2.5 m): the estimator beats it raw
    assert {"gnss_raw", "ins_solution", "smoother"} <= set(rep["baselines"])
    assert est["samples"] > 100 * (SIM_S - 4) and est["heading_rmse_deg"] < 1.0
    assert est["position_rmse_m"] < rep["baselines"]["gnss_raw"]["position_rmse_m"]
    li = rep["lidar"]
    assert li["recall_by_range"]["0-5"] > 0.9 and li["recall_by_range"]["5-10"] > 0.9
    assert li["precision"] > 0.9 and li["position_error_m"]["median"] < 0.1
    assert li["scans"] == rep["pipeline"]["lidar"]["outputs"][keys.CONES.key()]
    s = rep["slam"]
    assert s["landmarks_matched"] >= 20 and s["landmarks_false"] <= 0.1 * s["landmarks"]
    # the map lives in the estimator's frame: unaligned, it is off the truth by the estimator's GNSS error
    assert s["map_rmse_m"] < 0.2 and s["pose_rmse_m"] < 0.2
    assert s["map_rmse_unaligned_m"] < est["position_rmse_m"] + 0.5
    assert s["colour_errors"] <= 0.1 * s["landmarks_matched"]
    u = s["update_ms"]
    assert u["source"] == "pipeline" and 0 < u["p50"] <= u["p95"] <= u["max"]
    assert all(rep["pipeline"][name]["ran"] for name in SERVICES)
    text = json.dumps(public(rep), allow_nan=False)  # finite numbers only
    assert json.loads(text)["slam"]["landmarks"] == s["landmarks"]
    out = format_report(rep)
    assert "position RMSE" in out and "LiDAR cones" in out and "SLAM (" in out and "pipeline" in out
    # the same run, all outputs and SLAM health recorded (as `fsd run` records them): same figures, update
    # times from the health messages
    key = keys.HEALTH.key(service="slam")
    health = [Record(key, encode(_health(t0, p50, p99), key), t0, t0) for t0, p50, p99 in
              ((raw[0].stamp + 10**9, 2.0, 9.0), (raw[0].stamp + 2 * 10**9, 4.0, math.nan),
               (raw[0].stamp + 3 * 10**9, 3.5, 6.0))]
    rec = full_report(complete(raw, config) + health, config, smoother=False)
    assert rec["source"] == "recording" and not any(st["ran"] for st in rec["pipeline"].values())
    assert rec["estimator"]["position_rmse_m"] == est["position_rmse_m"]
    assert rec["slam"]["map_rmse_m"] == s["map_rmse_m"] and rec["lidar"] == li
    assert rec["slam"]["update_ms"] == {"p50": 3.5, "p95": None, "max": None, "p99": 9.0, "source": "health"}
    assert rec["outages"] == []
    # the estimator's output stopped for 1 s (a restart): `fsd eval` names the window and leaves it out
    done = complete(raw, config)
    states = [r for r in done if r.key == keys.STATE.key()]
    cut = (states[len(states) // 2].stamp, states[len(states) // 2].stamp + 10**9)
    holed = [r for r in done if not (r.key == keys.STATE.key() and cut[0] < r.stamp < cut[1])]
    gap = full_report(holed, config, smoother=False)
    assert [(w["service"], w["duration_s"]) for w in gap["outages"]] == [("estimator", pytest.approx(1.0, abs=0.02))]
    assert gap["counts"]["excluded_s"] == pytest.approx(2.0, abs=0.05)  # the window and the estimator's settle time
    assert gap["estimator"]["samples"] < rec["estimator"]["samples"]
    assert format_report(gap).startswith("== outages: 1 window(s)")


def _health(stamp: int, p50: float, p99: float) -> Health:
    return Health(header=Header(stamp), service="slam", pid=1, uptime_s=1.0, in_rates={}, out_rates={}, counts={},
                  latency_p50_ms=p50, latency_p99_ms=p99, last_error="", details={})


def test_cli_writes_the_json_report(raw, tmp_path, capsys) -> None:
    # a tiny recording: the first 6 s, no LiDAR
    t0 = raw[0].stamp
    tiny = tmp_path / "tiny.mcap"
    with McapSink(tiny) as sink:
        for r in raw:
            if r.stamp < t0 + 6_000_000_000 and not r.key.startswith("fsd/raw/ouster"):
                sink.write(r)
    out = tmp_path / "report.json"
    assert eval_cli([str(tiny), "--json", str(out), "--no-smoother", "--settle", "1.5"]) == 0
    rep = json.loads(out.read_text())
    assert rep["settle_s"] == 1.5 and "smoother" not in rep["baselines"]
    est, raw_gnss = rep["estimator"]["position_rmse_m"], rep["baselines"]["gnss_raw"]["position_rmse_m"]
    assert math.isfinite(est) and est < raw_gnss
    assert "lidar" not in rep and "slam" not in rep
    assert rep["pipeline"]["lidar"] == {"ran": False, "reason": "no input"}
    assert rep["pipeline"]["estimator"]["outputs"][keys.STATE.key()] > 500
    # no metadata (a file McapSink wrote without): the mission scored on the true cones, no truth driver's run
    assert rep["mission"]["driver"] == "truth" and not rep["mission"]["completed"]
    assert rep["mission"]["geometry"].startswith("the true cones")
    assert "names no track" in rep["baselines"]["truth_driver"]["reason"]
    captured = capsys.readouterr()
    assert "position RMSE" in captured.out and "fsd eval: estimator" in captured.err


def test_cli_without_truth_fails_cleanly(raw, tmp_path, capsys) -> None:
    path = tmp_path / "notruth.mcap"
    with McapSink(path) as sink:
        for r in raw[:20000]:
            if not r.key.startswith("fsd/truth") and not r.key.startswith("fsd/raw/ouster"):
                sink.write(r)
    assert eval_cli([str(path), "--quiet"]) == 2
    assert "no truth" in capsys.readouterr().err
    with pytest.raises(RecordingError, match=r"missing\.mcap: no such recording"):
        eval_cli([str(tmp_path / "missing.mcap")])

