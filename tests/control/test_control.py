"""The path follower on a known path, the DV requests, the autonomous system's transitions and watchdog."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.control.actuation import CarModel, dv_requests, emergency_requests
from services.control.as_state import NS, AsState, AutonomousSystem
from services.control.pursuit import PathFollower


def line(n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    return np.stack([np.arange(n, dtype=float), np.zeros(n)], 1), np.full(n, 10.0)


def test_on_the_path_it_steers_straight_and_tracks_the_speed():
    f = PathFollower()
    f.set_path(*line(), closed=False)
    r = f.request(5.0, 0.0, 0.0, 8.0)
    assert r is not None and abs(r.steer) < 1e-12 and r.cross_track == 0.0
    assert r.v_ref == 10.0 and r.accel == pytest.approx(2.0 * 2.0)  # the speed gain on 2 m/s short


def test_left_of_the_path_it_steers_right_and_says_how_far():
    f = PathFollower()
    f.set_path(*line(), closed=False)
    r = f.request(5.0, 0.8, 0.0, 8.0)
    assert r.steer < -0.05 and r.cross_track == pytest.approx(0.8)
    r2 = f.request(5.0, -0.8, 0.0, 8.0)
    assert r2.steer == pytest.approx(-r.steer) and r2.cross_track == pytest.approx(-0.8)


def test_pure_pursuit_matches_the_circle_through_the_goal():
    f = PathFollower()
    f.set_path(*line(), closed=False)
    p = f.p
    r = f.request(5.0, 1.0, 0.0, 0.0)  # standing: look-ahead = its minimum, goal 2 m ahead on the path
    lx, ly = 7.0 - (5.0 - p.cog_to_rear), -1.0  # the goal from the rear axle, body axes
    assert r.steer == pytest.approx(math.atan2(2 * p.wheelbase * ly, lx * lx + ly * ly), abs=0.02)


def test_requests_within_the_dbc_and_braking_as_pressure():
    car = CarModel()
    go = dv_requests(car, math.radians(10.0), 3.0, 5.0)
    assert go["DV_Steer"]["DV_Steer_AngleReq"] == 10.0 and go["DV_Brake"]["DV_Brake_Req"] == 0.0
    force = car.mass * 3.0 + 0.5 * car.air_density * car.cda * 25.0 + car.rolling_resistance * car.mass * 9.80665
    assert go["DV_Throttle"]["DV_Throttle_Req"] == round(100 * force * car.wheel_radius / car.drive_torque_max, 2)
    stop = dv_requests(car, math.radians(40.0), -12.0, 10.0)
    assert stop["DV_Throttle"]["DV_Throttle_Req"] == 0.0 and 0.0 < stop["DV_Brake"]["DV_Brake_Req"] <= 80.0
    assert stop["DV_Steer"]["DV_Steer_AngleReq"] == car.steer_limit_deg  # clamped inside the DBC's 30 deg
    assert emergency_requests(car)["DV_Brake"]["DV_Brake_Req"] == car.brake_max_bar


def test_state_machine_transitions_and_go_delay():
    s = AutonomousSystem()
    assert s.state is AsState.OFF
    with pytest.raises(ValueError, match="unknown mission"):
        s.arm("drag_race", 0)
    s.arm("trackdrive", 0)
    s.on_state(0, True)
    assert s.go(4 * NS) is AsState.READY  # the rules' 5 s in READY first
    s.on_state(4 * NS, True)
    s.on_state(5 * NS, True)
    assert s.go(5 * NS) is AsState.DRIVING
    assert s.finished(6 * NS, standstill=False) is AsState.DRIVING
    assert s.finished(6 * NS, standstill=True) is AsState.FINISHED
    assert s.check(60 * NS) is AsState.FINISHED  # final: the watchdog no longer applies


@pytest.mark.parametrize("fault, reason", [
    ("stale", "state stale"), ("invalid", "state flagged invalid"), ("heartbeat", "heartbeat of slam lost"),
    ("pose", "SLAM pose lost"),
])
def test_watchdog_trips_within_its_bound(fault, reason):
    s = AutonomousSystem()
    s.arm("trackdrive", 0)
    t = 0
    s.on_heartbeat("slam", t)
    s.on_pose(t)
    s.require_pose(t)
    for _ in range(600):  # 6 s of healthy 100 Hz input: READY, then DRIVING
        t += NS // 100
        s.on_state(t, True)
        s.on_heartbeat("slam", t)
        s.on_pose(t)
        s.go(t)
        assert s.check(t) in (AsState.READY, AsState.DRIVING)
    assert s.state is AsState.DRIVING
    last = t
    if fault == "invalid":
        s.on_state(t + NS // 100, False)
        assert s.state is AsState.EMERGENCY and s.reason == reason
        return
    bound = {"stale": s.params.state_timeout_s, "heartbeat": s.params.heartbeat_timeout_s,
             "pose": s.params.pose_timeout_s}[fault]
    while s.check(t) is AsState.DRIVING:
        t += NS // 1000
        if fault != "stale":
            s.on_state(t, True)
        if fault != "heartbeat":
            s.on_heartbeat("slam", t)
        if fault != "pose":
            s.on_pose(t)
    assert s.reason == reason and (t - last) / NS == pytest.approx(bound, abs=0.002)
