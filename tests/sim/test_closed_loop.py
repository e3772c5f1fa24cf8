"""The fast closed loop: the product's planner and controller drive the simulated car through the DV_* CAN frames
(ideal perception in this step), against the truth driver on the same track."""

from __future__ import annotations

import pytest

from services.sim.cli import load_track
from services.sim.closed_loop import DvActuators, run_closed_loop
from services.sim.vehicle import VehicleParams


@pytest.mark.parametrize("mission, lap_ratio", [("acceleration", 1.6), ("autocross", 1.30)])
def test_the_stack_completes_clean(mission, lap_ratio):
    track = load_track(mission)
    stack = run_closed_loop(track, mission, "stack", t_max_s=90)
    truth = run_closed_loop(track, mission, "truth", t_max_s=90)
    assert stack.completed and stack.cones_hit == 0 and stack.emergency_stops == 0
    assert truth.completed and truth.cones_hit == 0
    assert len(stack.lap_times_s) == len(truth.lap_times_s) == 1
    assert stack.lap_times_s[0] <= lap_ratio * truth.lap_times_s[0]
    assert stack.cross_track_rmse_m <= 0.25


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
