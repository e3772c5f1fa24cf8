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


def _state(stamp: int, x: float, y: float = 0.0, yaw: float = 0.0, vx: float = 5.0):
    from schemas import Header
    from schemas import messages as m

    return m.VehicleState(header=Header(stamp, 0, "enu"), x=np.array([x, y, yaw, vx, 0.0, 0.0]),
                          cov=np.eye(6) * 1e-6, flags=0, newest_age_ns=0, accel=np.zeros(2))


def test_control_core_ticks_the_dv_commands_and_the_status():
    from schemas import Header, keys
    from schemas import messages as m
    from services.control.core import ControlCore, ControlSettings

    core = ControlCore(ControlSettings(mission="autocross"))
    assert [k for k, _ in core.tick(0)][:4] == [keys.CAN_COMMAND.key("vehicle")] * 4  # no state: brakes held
    path_xy = np.stack([np.arange(0.0, 60.0), np.zeros(60)], 1)
    states = []
    for i in range(700):  # 7 s at 100 Hz: armed, READY 5 s, then DRIVING; a path every 100 ms as the planner's
        t = i * 10_000_000
        if i % 10 == 0:
            core.handle(keys.PLANNED_PATH.key(), m.PlannedPath(header=Header(t), xy=path_xy, speed=np.full(60, 8.0),
                                                                closed=False, crossings=0, finishing=False))
        core.handle(keys.STATE.key(), _state(t, 0.05 * i))
        out = core.tick(t)
        states += [msg.state for k, msg in out if k == keys.AS_STATUS.key()]
    assert states == [AsState.READY, AsState.DRIVING]  # OFF went with the first tick
    cmds = {msg.message: msg.signals for k, msg in out if k == keys.CAN_COMMAND.key("vehicle")}
    assert set(cmds) == {"DV_Steer", "DV_Throttle", "DV_Brake", "DV_Status"}
    assert cmds["DV_Status"]["DV_AS_State"] == AsState.DRIVING and cmds["DV_Throttle"]["DV_Throttle_Req"] > 0
    assert abs(cmds["DV_Steer"]["DV_Steer_AngleReq"]) < 0.01  # on the line
    out = core.tick(7_200_000_000)  # no state for 210 ms: the watchdog
    status = [msg for k, msg in out if k == keys.AS_STATUS.key()]
    assert status and status[0].state == AsState.EMERGENCY and status[0].reason == "state stale"
    cmds = {msg.message: msg.signals for k, msg in out if k == keys.CAN_COMMAND.key("vehicle")}
    assert cmds["DV_Brake"]["DV_Brake_Req"] == CarModel().brake_max_bar and cmds["DV_Throttle"]["DV_Throttle_Req"] == 0


def test_planner_core_plans_from_the_map_and_counts_the_timing_line():
    from schemas import Header, keys
    from schemas import messages as m
    from schemas.enums import ConeColour
    from services.planner.core import PlannerCore, PlannerSettings

    xs = np.arange(1, 16) * 4.0
    cones = np.vstack([np.stack([xs, np.full(15, 1.75)], 1), np.stack([xs, np.full(15, -1.75)], 1),
                       [[20.0, 1.75], [20.0, -1.75]]])
    colour = np.array([ConeColour.BLUE] * 15 + [ConeColour.YELLOW] * 15 + [ConeColour.BIG_ORANGE] * 2, np.uint8)
    keep = ~np.isclose(cones[:, 0], 20.0) | (colour == ConeColour.BIG_ORANGE)  # the line's pair replaces two
    cones, colour = cones[keep], colour[keep]
    n = len(cones)
    core = PlannerCore(PlannerSettings(mission="acceleration", plan_period_s=0.1))
    core.handle(keys.SLAM_MAP.key(), m.ConeMap(header=Header(0), ids=np.arange(n, dtype=np.uint32), xy=cones,
                                               cov=np.zeros((n, 2, 2)), colour=colour,
                                               sightings=np.ones(n, np.uint32)))
    paths = []
    for i in range(400):  # 4 s at 100 Hz, 8 m/s along the straight
        out = core.handle(keys.STATE.key(), _state(i * 10_000_000, 0.08 * i, vx=8.0))
        paths += [msg for _, msg in out]
    assert len(paths) == 40  # one per plan period
    first = paths[0]
    assert first.xy[0, 0] == 0.0 and first.xy[-1, 0] > 55.0 and np.max(np.abs(first.xy[:, 1])) < 1e-9
    assert first.speed[0] == 8.0 and first.speed[-1] == 0.0
    assert core.crossings == 1 and paths[-1].crossings == 1 and not paths[-1].finishing  # passed the start line


@pytest.mark.parametrize("silent, reason, bound_s", [("planner_path", "planned path stale", 1.0),
                                                      ("lidar", "heartbeat of lidar lost", 3.0)])
def test_control_core_stops_the_car_when_a_service_goes_silent(silent, reason, bound_s):
    """Driving on fresh states, then the planner's paths or the lidar's health stop: EMERGENCY within the
    watchdog's bound of the last one (health dated by the control's own clock, as its stamps are the sender's
    wall clock); a service not in `heartbeats` may stop without effect."""
    from schemas import Header, keys
    from schemas import messages as m
    from services.control.core import ControlCore, ControlSettings

    core = ControlCore(ControlSettings(mission="autocross"))
    path_xy = np.stack([np.arange(0.0, 200.0), np.zeros(200)], 1)

    def health(service: str) -> m.Health:
        return m.Health(header=Header(1_800_000_000_000_000_000), service=service, pid=1, uptime_s=1.0)

    last, tripped = None, None
    for i in range(1500):  # 15 s at 100 Hz; the service goes silent at 8 s (DRIVING since ~5 s)
        t = i * 10_000_000
        talking = t < 8_000_000_000
        core.handle(keys.STATE.key(), _state(t, 0.05 * i))
        if i % 10 == 0 and (talking or silent != "planner_path"):
            core.handle(keys.PLANNED_PATH.key(), m.PlannedPath(header=Header(t), xy=path_xy, speed=np.full(200, 5.0),
                                                                closed=False, crossings=0, finishing=False))
            last = t if silent == "planner_path" and talking else last
        if i % 100 == 0:
            for service in ("gateway", "estimator", "unlisted"):
                core.handle(keys.HEALTH.key(service=service), health(service))
            if talking or silent != "lidar":
                core.handle(keys.HEALTH.key(service="lidar"), health("lidar"))
                last = t if silent == "lidar" else last
        for k, msg in core.tick(t):
            if k == keys.AS_STATUS.key() and msg.state == AsState.EMERGENCY:
                tripped = (t, msg.reason)
        if tripped:
            break
    assert tripped is not None and tripped[1] == reason
    assert bound_s <= (tripped[0] - last) / NS <= bound_s + 0.02  # inputs dated by the previous tick


def test_offline_the_control_is_ticked_as_its_node_ticks_it():
    """`fsd process control` / the offline pipeline (services/runtime/harness.drive): the core's tick every
    period_s from the first input's stamp, each before the inputs stamped after it; 4 DV frames per 10 ms."""
    from schemas import Header, encode, keys
    from schemas import messages as m
    from services.common.record import Record
    from services.control.core import ControlCore, ControlSettings
    from services.runtime.harness import drive

    path_xy = np.stack([np.arange(0.0, 60.0), np.zeros(60)], 1)
    recs = []
    t0 = 1_000_000_000
    for i in range(200):  # 1 s of states at 200 Hz, a path every 100 ms
        t = t0 + i * 5_000_000
        if i % 20 == 0:
            path = m.PlannedPath(header=Header(t), xy=path_xy, speed=np.full(60, 8.0), closed=False, crossings=0,
                                 finishing=False)
            recs.append(Record(keys.PLANNED_PATH.key(), encode(path, keys.PLANNED_PATH.key()), t, t, 0))
        recs.append(Record(keys.STATE.key(), encode(_state(t, 0.0), keys.STATE.key()), t, t, i))
    out = list(drive(ControlCore(ControlSettings(mission="autocross")), recs))
    cmd = [r for r in out if r.key == keys.CAN_COMMAND.key("vehicle")]
    ticks = sorted({r.stamp for r in cmd})
    assert ticks[0] == t0 and np.all(np.diff(ticks) == 10_000_000)
    assert len(ticks) == 100 and len(cmd) == 4 * 100  # t0 .. t0 + 0.99 s (the last input is at t0 + 0.995 s)
    assert any(r.key == keys.AS_STATUS.key() for r in out)
