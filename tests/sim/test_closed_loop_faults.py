"""Faults while the stack drives (issue #16), in the fast closed loop on ideal perception: the estimator killed
mid-lap. The control's watchdog must request the emergency brake within 0.2 s of the last state, and the car
stand within the emergency braking distance (taken here as the distance at 8 m/s^2 average deceleration plus
the 0.2 s before the request: this project's reading of the rules' EBS performance, not a quoted figure)."""

from __future__ import annotations

import numpy as np

from schemas import keys
from services.common.timebase import SIM_EPOCH_NS
from services.control.as_state import AsState
from services.runtime import carconfig
from services.sim.cli import load_track
from services.sim.closed_loop import (
    DvActuators,
    InProcessStack,
    LoopDriver,
    LoopParams,
    TruthFeed,
    driving_config,
    driving_cores,
)
from services.sim.scenario import Scenario
from services.sim.vehicle import VehicleParams

LOST_AT_S = 12.0
EBS_DECEL = 8.0  # [m/s^2]
REQUEST_S = 0.2


def test_the_estimator_killed_mid_lap_brakes_within_bound():
    track = load_track("autocross")
    loop = LoopParams(state_lost_at_s=LOST_AT_S)
    planner, control = driving_cores("autocross", 1, loop=loop)
    stack = InProcessStack(driving_config(carconfig.load()), ("gateway",), (("planner", planner), ("control", control)))
    params = VehicleParams()
    driver = LoopDriver(stack, control, DvActuators(params), SIM_EPOCH_NS, TruthFeed(track, loop))
    sc = Scenario(track, 1, params, commander=driver)
    t_lost = SIM_EPOCH_NS + round(LOST_AT_S * 1e9)
    speed_at_loss, path = None, []
    while sc.k < round(40.0 / sc.dt):
        s = sc.step()
        t = SIM_EPOCH_NS + s.t_ns
        if speed_at_loss is None and t >= t_lost:
            speed_at_loss = s.vx
        if t >= t_lost:
            path.append((s.x, s.y, s.vx))
            if abs(s.vx) < 0.05:
                break
    assert speed_at_loss is not None and speed_at_loss > 5.0  # at speed when the state stops
    statuses = [msg for key, msg in driver.outputs if key == keys.AS_STATUS.key()]
    emergency = next(st for st in statuses if st.state == AsState.EMERGENCY)
    last_state = stack.latest[keys.STATE.key()].header.stamp
    assert t_lost - 10_000_000 <= last_state < t_lost  # the last state: one control period before the loss
    assert 0 < (emergency.header.stamp - last_state) / 1e9 <= REQUEST_S, emergency
    assert "state" in emergency.reason
    xy = np.array([(x, y) for x, y, _ in path])
    stop = float(np.hypot(*np.diff(xy, axis=0).T).sum())
    allowed = speed_at_loss * REQUEST_S + speed_at_loss**2 / (2 * EBS_DECEL)
    print(f"request after {(emergency.header.stamp - last_state) / 1e6:.0f} ms, stopped in {stop:.2f} m from "
          f"{speed_at_loss:.2f} m/s (allowed {allowed:.2f} m)")
    assert abs(path[-1][2]) < 0.05 and stop <= allowed, (stop, allowed, speed_at_loss)
    assert control.emergencies == 1 and not s.done
