"""The fast closed loop: the product's planner and controller drive the simulated car through the DV_* CAN frames
(ideal perception in this step), against the truth driver on the same track."""

from __future__ import annotations

import pytest

from services.sim.cli import load_track
from services.sim.closed_loop import DvActuators, run_closed_loop
from services.sim.vehicle import VehicleParams


@pytest.mark.parametrize("mission, lap_ratio, laps, xte", [("acceleration", 1.05, 1, 0.25), ("skidpad", 1.15, 4, 0.25),
                                                           ("autocross", 1.15, 1, 0.25), ("trackdrive", 1.15, 2, 0.25)])
def test_the_stack_completes_clean(mission, lap_ratio, laps, xte):
    """Each discipline on its built-in track (trackdrive: 2 of its 10 laps), ideal perception, against the truth
    driver: completed, no cone, no emergency stop; trackdrive's laps after the first (the map known) within
    1.10x the truth driver's (#16's target)."""
    track = load_track(mission, laps if mission == "trackdrive" else None)
    stack = run_closed_loop(track, mission, "stack", t_max_s=90)
    truth = run_closed_loop(track, mission, "truth", t_max_s=90)
    assert stack.completed and stack.cones_hit == 0 and stack.emergency_stops == 0
    assert truth.completed and truth.cones_hit == 0
    assert len(stack.lap_times_s) == len(truth.lap_times_s) == laps  # skidpad: 2 right + 2 left circles
    ratios = [s / t for s, t in zip(stack.lap_times_s, truth.lap_times_s, strict=True)]
    assert max(ratios) <= lap_ratio
    if mission == "trackdrive":
        assert max(ratios[1:]) <= 1.10, ratios
    assert stack.cross_track_rmse_m <= xte


@pytest.mark.parametrize("name, mission, overrides", [
    ("acceleration", "acceleration", {"services.planner.acceleration_stop_m": 20.0}),  # its exit lane is 25 m
    ("skidpad", "skidpad", {}), ("small_track", "autocross", {})])
def test_every_track_file_in_the_repository_completes_clean(name, mission, overrides):
    """tests/data/tracks (EUFS's layouts), ideal perception: completed, no cone, no emergency stop, within the
    autocross pace target of the truth driver. EUFS's acceleration.csv closes its exit lane 25 m past the finish,
    not the rules' 100 m: the car's config says so (acceleration_stop_m), as a team's would for such a venue."""
    from services.runtime import carconfig
    from tests.conftest import ROOT

    track = load_track(str(ROOT / "tests" / "data" / "tracks" / f"{name}.csv"))
    config = carconfig.load(None, overrides)
    stack = run_closed_loop(track, mission, "stack", t_max_s=90, config=config)
    truth = run_closed_loop(track, mission, "truth", t_max_s=90, config=config)
    assert stack.completed and stack.cones_hit == 0 and stack.emergency_stops == 0
    assert sum(stack.lap_times_s) <= 1.30 * sum(truth.lap_times_s)


def test_the_car_side_decodes_the_frames_and_brakes_in_an_emergency():
    from services.gateway.commands import DEFAULT_ALLOW_LIST, CommandEncoder
    from services.gateway.dbc_map import DEFAULT_DBC_PATHS, load_dbcs

    p = VehicleParams()
    act = DvActuators(p)
    enc = CommandEncoder(load_dbcs(DEFAULT_DBC_PATHS), DEFAULT_ALLOW_LIST)
    for name, sig in (("DV_Steer", {"DV_Steer_AngleReq": -12.5}), ("DV_Throttle", {"DV_Throttle_Req": 40.0}),
                      ("DV_Brake", {"DV_Brake_Req": 0.0}), ("DV_Status", {"DV_AS_State": 3})):
        _, ident, data = enc.encode({"bus": "vehicle", "message": name, "signals": sig})
        act.on_frame(ident, data)
    cmd = act.command()
    assert cmd.steer == pytest.approx(-0.21817, abs=1e-4) and cmd.drive_torque == pytest.approx(0.4 * 450.0)
    act.on_frame(0x181, b"\x00")  # a short frame: counted, the last demand stays
    assert act.bad == 1 and act.command() == cmd
    _, ident, data = enc.encode({"bus": "vehicle", "message": "DV_Status", "signals": {"DV_AS_State": 4}})
    act.on_frame(ident, data)
    assert act.command().brake_torque == p.brake_torque_max and act.command().drive_torque == 0.0


@pytest.mark.slow
def test_fsd_sim_driver_stack_on_its_own_perception(tmp_path, capsys):
    """Acceleration on the services' own perception (gateway, ins, estimator, lidar, slam in-process): the car
    finishes clean, and the recording holds the services' outputs beside the simulator's raw streams; `fsd eval`
    scores the mission from the recording as the loop did, beside the truth driver's run (~45 s on 2 cores)."""
    import json

    from schemas import keys
    from services.cli.main import main
    from services.recorder.mcap_io import read_records

    out = tmp_path / "run.mcap"
    assert main(["sim", "--track", "acceleration", "--driver", "stack", "--quiet", "-o", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    mission = report["mission"]
    assert mission["completed"] and mission["cones_hit"] == 0 and mission["emergency_stops"] == 0
    assert mission["mission"] == "acceleration" and mission["perception"].startswith("stack")
    # the rule book's straight (services/planner/acceleration.py): full throttle to the finish line
    assert len(mission["lap_times_s"]) == 1 and 3.5 < mission["lap_times_s"][0] < 4.5
    assert mission["cross_track_rmse_m"] < 0.25
    counts = report["keys"]
    assert counts[keys.STATE.key()] > 1000 and counts[keys.SLAM_MAP.key()] > 10 and counts[keys.CONES.key()] > 100
    assert counts[keys.RAW_CAN.key(bus="vehicle")] > 0
    states = [r for r in read_records(out, topics=[keys.STATE.key()])]
    assert [r.seq for r in states] == list(range(len(states)))  # every output recorded, numbered

    rep_path = tmp_path / "r.json"
    assert main(["eval", str(out), "--json", str(rep_path), "--quiet", "--no-smoother", "--plots", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    rep = json.loads(rep_path.read_text())
    scored, truth = rep["mission"], rep["baselines"]["truth_driver"]
    assert scored["driver"] == "stack" and scored["mission"] == "acceleration"
    assert scored["geometry"] == "track acceleration"
    assert scored["completed"] and scored["cones_hit"] == 0 and scored["emergency_stops"] == 0
    for k in ("lap_times_s", "cross_track_rmse_m", "peak_lat_accel_mps2"):  # the loop's own figures, from the file
        assert scored[k] == mission[k], k
    assert truth["driver"] == "truth" and truth["completed"] and truth["cones_hit"] == 0
    # as fast as the truth driver: both at the car's traction limit on the straight (7.2 s on the midline)
    assert truth["source"] == "fast closed loop" and mission["lap_times_s"][0] <= 1.05 * truth["lap_times_s"][0]
    assert "truth_driver" not in text.split("mission acceleration")[0]  # not an estimator column
    assert (tmp_path / "mission.png").stat().st_size > 20_000


def test_the_stack_is_the_default_driver() -> None:
    """`fsd sim` / `fsd run`: the stack drives the track's discipline unless --driver truth, or --no-lidar alone."""
    from services.sim.cli import load_track, resolve_driver

    skidpad = load_track("skidpad")
    assert resolve_driver(None, None, False, skidpad) == ("stack", "skidpad")
    assert resolve_driver(None, "autocross", False, skidpad) == ("stack", "autocross")
    assert resolve_driver("truth", "autocross", False, skidpad) == ("truth", None)
    assert resolve_driver(None, None, True, skidpad) == ("truth", None)  # no LiDAR: the truth driver


@pytest.mark.parametrize("argv, problem", [
    (["--track", "acceleration", "--driver", "stack", "--no-lidar"], "need the LiDAR"),
    (["--track", "acceleration", "--mission", "acceleration", "--no-lidar"], "need the LiDAR"),
])
def test_fsd_sim_driver_stack_refusals_are_one_line(tmp_path, capsys, argv, problem):
    from services.cli.main import main

    assert main(["sim", *argv, "--quiet", "-o", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and problem in err[0]
