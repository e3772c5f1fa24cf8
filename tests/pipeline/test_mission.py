"""`fsd eval`'s mission section (services/pipeline/mission.py) on constructed truth: cones hit, lap times from the
timing-line crossings, cross-track error, peak lateral acceleration, emergency stops and the completion rule."""

from __future__ import annotations

import numpy as np
import pytest

from schemas import Header, encode, keys
from schemas import messages as m
from schemas.enums import ConeColour
from services.common.record import Record
from services.pipeline.mission import add_mission, format_mission, score_recording
from services.sim.track import StopZone, TimingLine, Track

HZ = 200
STEP_NS = 1_000_000_000 // HZ


def _track() -> Track:
    """A 20 m timed straight (lines at x = 0 and x = 20), the stop zone x 20..35, the centreline 0.1 m left."""
    cones = np.array([(10.0, 0.0), (12.0, 0.8), (14.0, -0.9), (40.0, 0.0)])
    colours = [ConeColour.ORANGE] * 4
    lines = [TimingLine((0.0, 0.0), 0.0, 1.5), TimingLine((20.0, 0.0), 0.0, 1.5)]
    return Track("straight", cones, colours, (-5.0, 0.0, 0.0), np.array([(-10.0, 0.1), (50.0, 0.1)]), False,
                 "acceleration", 1, StopZone.rectangle((20.0, 0.0), 0.0, 15.0, 3.0), lines)


def _truth(stop_x: float = 30.0, speed: float = 10.0, rest_s: float = 0.5) -> list[Record]:
    """The car along y = 0 at `speed` from x = -5 to stop_x, then standing for rest_s; one sample's lateral
    acceleration 3.2 m/s^2."""
    out = []
    move_ns = round((stop_x + 5.0) / speed * 1e9)
    for k in range((move_ns + round(rest_s * 1e9)) // STEP_NS + 1):
        t = k * STEP_NS
        moving = t <= move_ns
        x = -5.0 + speed * t / 1e9 if moving else stop_x
        ts = m.TruthState(header=Header(t, k, "enu"), pose=np.array([x, 0.0, 0.0]),
                          vel=np.array([speed if moving and (t < move_ns or not rest_s) else 0.0, 0.0]), yaw_rate=0.0,
                          accel=np.array([0.0, 3.2 if k == 300 else 0.0]), wheel_omega=np.zeros(4), steering=0.0,
                          brakes=np.zeros(2), slip_angle=0.0, lap=0)
        out.append(Record(keys.TRUTH_STATE.key(), encode(ts, keys.TRUTH_STATE.key()), t, t, k))
    return out


def _cones(track: Track) -> Record:
    n = len(track.cones_xy)
    cmap = m.ConeMap(header=Header(0), ids=np.arange(n, dtype=np.uint32), xy=track.cones_xy, cov=np.zeros((n, 2, 2)),
                     colour=track.colours.astype(np.uint8), sightings=np.zeros(n, np.uint32))
    return Record(keys.TRUTH_CONES.key(), encode(cmap, keys.TRUTH_CONES.key()), 0, 0, 0)


def _status(stamp: int, state: int, reason: str) -> Record:
    msg = m.AutonomousStatus(header=Header(stamp), state=state, mission="acceleration", reason=reason)
    return Record(keys.AS_STATUS.key(), encode(msg, keys.AS_STATUS.key()), stamp, stamp, 0)


def test_the_figures_of_a_constructed_run() -> None:
    track = _track()
    sec, why, _ = score_recording([_cones(track), *_truth()], {"laps": "1"}, track)
    assert why == "" and sec["driver"] == "truth" and sec["mission"] == "acceleration"
    # the body's footprint reaches 0.71 + 0.114 m either side: the cones at y = 0 and 0.8 are hit, -0.9 and the one
    # past the stop (x = 40, 10 m ahead of the standing car) not
    assert sec["cones_hit"] == 2
    # the line at x = 0 crossed at t = 0.5 s, the one at x = 20 at t = 2.5 s
    assert sec["crossings"] == 2 and sec["lap_times_s"] == [2.0]
    assert sec["cross_track_rmse_m"] == pytest.approx(0.1, abs=1e-9)
    assert sec["peak_lat_accel_mps2"] == 3.2
    assert sec["completed"] and sec["stands_in_stop_zone"] and sec["emergency_stops"] == 0


@pytest.mark.parametrize("truth, problem", [
    (dict(stop_x=15.0), "no finish"),  # stops before the finish line: one crossing
    (dict(stop_x=38.0), "past the zone"),  # crosses both but stands beyond the stop zone (x 20..35)
    (dict(rest_s=0.0), "still rolling"),  # the recording ends at 10 m/s
])
def test_not_completed(truth, problem) -> None:
    track = _track()
    sec, _, _ = score_recording([_cones(track), *_truth(**truth)], {"laps": "1"}, track)
    assert not sec["completed"], problem


def test_the_stack_driving_and_its_emergency_stops() -> None:
    track = _track()
    status = [_status(0, 1, ""), _status(10, 2, "armed"), _status(20, 3, "go"), _status(30, 4, "no pose"),
              _status(40, 4, "no state"), _status(50, 2, "re-armed"), _status(60, 4, "no pose"),
              _status(70, 5, "finished")]
    sec, _, _ = score_recording([_cones(track), *_truth(), *status], {"mission": "trackdrive"}, track)
    # two entries into AS state 4 (a changed reason while in it is the same stop); the mission is the status's
    assert sec["driver"] == "stack" and sec["emergency_stops"] == 2 and sec["mission"] == "acceleration"
    assert sec["as_finished"] is True


def test_without_the_track_the_geometry_comes_from_the_cones() -> None:
    """Big orange cone pairs as the timing lines, the planner's midline as the centreline, no stop zone."""
    track = _track()
    track.cones_xy = np.array([(0.0, 1.5), (0.0, -1.5), (20.0, 1.5), (20.0, -1.5),
                               *[(x, s) for x in range(2, 40, 4) for s in (1.5, -1.5)]], float)
    track.colours = np.array([ConeColour.BIG_ORANGE] * 4 + [ConeColour.BLUE, ConeColour.YELLOW] * 10, np.int8)
    sec, _, _ = score_recording([_cones(track), *_truth(stop_x=38.0)], {}, None, "no track")
    assert sec["geometry"].startswith("the true cones") and sec["crossings"] == 2 and sec["lap_times_s"] == [2.0]
    assert sec["cross_track_rmse_m"] == pytest.approx(0.0, abs=1e-6) and sec["cones_hit"] == 0
    assert sec["completed"]  # no stop zone known: standing after the finish is enough


def test_no_truth_no_section_and_an_unknown_track_says_why(tmp_path) -> None:
    report: dict = {}
    add_mission(report, [_cones(_track())], {"track": "straight"})
    assert "mission" not in report and "no truth state" in report["mission_error"]
    assert format_mission(report) == [f"mission: {report['mission_error']}"]
    report = {}
    add_mission(report, [_cones(_track()), *_truth()], {"track": str(tmp_path / "gone.csv")}, tmp_path)
    assert report["mission"]["driver"] == "truth"
    assert "cannot be rebuilt" in report["baselines"]["truth_driver"]["reason"]
    assert report["plots"] == [str(tmp_path / "mission.png")] and (tmp_path / "mission.png").stat().st_size > 10_000
    text = "\n".join(format_mission(report))
    assert "truth driver not run" in text and "cones hit" in text


@pytest.mark.slow
def test_fsd_eval_of_a_truth_driven_recording(tmp_path, capsys) -> None:
    """`fsd sim --track acceleration -o x.mcap` (the truth driver), then `fsd eval`: driver "truth", completed,
    its own run taken as the truth driver's baseline (~15 s on 2 cores)."""
    import json

    from services.cli.main import main
    from services.recorder.mcap_io import read_metadata

    out = tmp_path / "x.mcap"
    assert main(["sim", "--track", "acceleration", "--quiet", "--no-lidar", "-o", str(out)]) == 0
    meta = read_metadata(out)
    assert meta["driver"] == "truth" and meta["mission"] == "acceleration" and meta["track"] == "acceleration"
    capsys.readouterr()
    assert main(["eval", str(out), "--json", str(tmp_path / "r.json"), "--quiet", "--no-smoother"]) == 0
    text = capsys.readouterr().out
    rep = json.loads((tmp_path / "r.json").read_text())
    sec, base = rep["mission"], rep["baselines"]["truth_driver"]
    assert sec["driver"] == "truth" and sec["completed"] and sec["cones_hit"] == 0 and sec["emergency_stops"] == 0
    assert sec["as_finished"] is None and 3.0 < sec["lap_times_s"][0] < 5.0
    assert base["source"].startswith("the recording") and base["lap_times_s"] == sec["lap_times_s"]
    assert "mission acceleration" in text and "recorded (truth)" in text
