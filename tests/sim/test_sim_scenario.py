"""Driven runs: shared CSVs and built-in tracks to the end, no cone touched, stop in the zone."""

from __future__ import annotations

import pytest

from services.sim.scenario import Scenario
from services.sim.track_builtin import acceleration, autocross, skidpad, trackdrive
from services.sim.track_csv import load_track_csv
from services.sim.vehicle import VehicleParams

from .helpers import TRACKS, cone_clearance, drive

CASES = {
    "csv_acceleration": (lambda: load_track_csv(TRACKS / "acceleration.csv"), None, 1),
    "csv_skidpad": (lambda: load_track_csv(TRACKS / "skidpad.csv"), None, 4),
    "csv_small_track": (lambda: load_track_csv(TRACKS / "small_track.csv"), 2, 2),
    "acceleration": (acceleration, None, 1),
    "skidpad": (skidpad, None, 4),
    "autocross": (autocross, None, 1),
    "trackdrive_2_laps": (lambda: trackdrive(laps=2), 2, 2),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_drives_to_the_end_without_touching_cones(case):
    make, laps, expect_laps = CASES[case]
    track = make()
    samples, last = drive(track, laps)
    params = VehicleParams()
    assert last.done and last.lap == expect_laps
    assert track.stop_zone.contains(last.x, last.y)
    assert abs(last.vx) < 0.05
    assert cone_clearance(track, samples, params) >= params.width / 2
    # time base: integer ns from 0 at the physics rate
    assert samples[0].t_ns == 0 and samples[1].t_ns == 10_000_000
    assert max(s.vx for s in samples) > 8.0  # it really drove


def test_acceleration_run_is_full_throttle_then_brakes_in_the_stop_area():
    track = acceleration()
    samples, _ = drive(track, every=1)
    finish = track.timing_lines[1]
    at_finish = next(s for s in samples if finish.signed_distance(s.x, s.y) >= 0)
    assert at_finish.vx > 24.0 and at_finish.t_ns / 1e9 < 4.5
    before = [s for s in samples if 5.0 < s.x < finish.centre[0] - 5.0]
    assert all(s.brake_pressure_front == 0.0 for s in before)
    assert min(s.ax for s in before) > 2.0  # accelerating all the way
    braking = [s for s in samples if s.x > finish.centre[0] and s.brake_pressure_front > 1e5]
    assert braking and max(s.brake_pressure_front for s in braking) > 2e6
    assert all(s.wheel_omega[0] * 0.2 <= s.vx + 1e-6 for s in braking)


def test_stepper_samples_are_consistent():
    sc = Scenario(autocross(), laps=1)
    first = sc.sample()
    assert first.t_ns == 0 and (first.x, first.y) == pytest.approx(autocross().start_pose[:2])
    for _ in range(3000):
        s = sc.step()
    assert s.t_ns == 3_000_000_000 and not s.done and s.lap == 0
    assert s.vx > 5.0 and len(s.wheel_omega) == 4 and -3.2 < s.yaw < 3.2


def test_bad_arguments_rejected():
    with pytest.raises(ValueError, match="dt"):
        Scenario(skidpad(), dt=0.5)
    with pytest.raises(ValueError, match="laps"):
        Scenario(autocross(), laps=0)


def test_a_car_its_own_driver_takes_off_the_track_ends_the_run() -> None:
    """Full lock and throttle from the acceleration start: the car circles off the straight; the run ends once
    it is OFF_COURSE_M from the line (not at the 900 s time limit), and is not done."""
    from services.sim.scenario import OFF_COURSE_M, Scenario
    from services.sim.track_builtin import builtin_track
    from services.sim.vehicle import Command

    sc = Scenario(builtin_track("acceleration"), commander=lambda t_ns, st: Command(steer=0.3, drive_torque=300.0))
    while not sc.off_course and sc.t_ns < 30e9:
        sc.step()
    assert sc.off_course and not sc.done
    assert sc.t_ns < 15e9 and sc.driver.offset > OFF_COURSE_M
