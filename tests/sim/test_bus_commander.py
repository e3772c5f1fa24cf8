"""The simulated car's side of the live command path: DV_* frames as the gateway encodes them, over the fsdloop
hub, decoded into the vehicle model's demand (services/sim/live.py BusCommander)."""

from __future__ import annotations

import math
import threading
import time

import can
import pytest

from schemas import Header, keys
from schemas import messages as m
from services.canbus.hub import CanHub
from services.control.as_state import AsState
from services.gateway.core import GatewaySettings
from services.gateway.service import build_core
from services.runtime import carconfig
from services.sim.closed_loop import driving_config
from services.sim.live import BusCommander
from services.sim.vehicle import VehicleParams, VehicleState

MS = 1_000_000


def _frames(requests: dict[str, dict[str, float]]) -> list[m.CanFrame]:
    """The gateway core's encoding of the control's CanCommands (allow-list opened as `fsd run --mission` does)."""
    core = build_core(GatewaySettings.from_config(driving_config(carconfig.load())))
    out = []
    for name, signals in requests.items():
        cmd = m.CanCommand(header=Header(1, 0, ""), bus="vehicle", message=name, signals=signals)
        out += [f for k, f in core.handle(keys.CAN_COMMAND.key("vehicle"), cmd) if keys.CAN_TX.matches(k)]
    assert len(out) == len(requests), core.counts
    return out


def test_dv_frames_over_the_hub_become_the_exact_demand() -> None:
    params = VehicleParams()
    cmd = BusCommander(params, timeout_s=0.5)
    hub = CanHub(port=0).start()
    car = can.Bus(channel="vehicle", interface="fsdloop", port=hub.port)
    gateway = can.Bus(channel="vehicle", interface="fsdloop", port=hub.port)
    stop = threading.Event()
    reader = threading.Thread(target=cmd.read, args=(car, stop), daemon=True)
    reader.start()
    st = VehicleState()
    try:
        # before any command the brakes are held
        assert cmd(0, st).brake_torque == params.brake_torque_max
        frames = _frames({"DV_Steer": {"DV_Steer_AngleReq": -12.5}, "DV_Throttle": {"DV_Throttle_Req": 40.0},
                          "DV_Brake": {"DV_Brake_Req": 0.0}, "DV_Status": {"DV_AS_State": float(AsState.DRIVING)}})
        for f in frames:
            gateway.send(can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False))
        deadline = time.monotonic() + 5.0
        while cmd.actuators.frames < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cmd.actuators.frames == 4 and cmd.actuators.bad == 0
        c = cmd(10 * MS, st)
        assert c.steer == pytest.approx(math.radians(-12.5), abs=1e-9)
        assert c.drive_torque == pytest.approx(0.40 * params.drive_torque_max, rel=1e-9)
        assert c.brake_torque == 0.0
        assert cmd.actuators.as_state == AsState.DRIVING
        # no command for longer than the timeout (simulated time): brakes, counted once
        assert cmd(400 * MS, st).drive_torque > 0
        assert cmd(600 * MS, st).brake_torque == params.brake_torque_max
        assert cmd(700 * MS, st).brake_torque == params.brake_torque_max
        assert cmd.timeouts == 1
        # EMERGENCY: the EBS brakes whatever the requests say; at rest for rest_s the run is over
        (status,) = _frames({"DV_Status": {"DV_AS_State": float(AsState.EMERGENCY)}})
        cmd.on_frame(status.arbitration_id, bytes(status.data))
        c = cmd(710 * MS, st)
        assert (c.drive_torque, c.brake_torque) == (0.0, params.brake_torque_max)
        assert not cmd.over
        cmd(1_709 * MS, st)
        assert not cmd.over
        cmd(1_711 * MS, st)
        assert cmd.over
        # a frame that is not a DV frame is counted, the demand stays
        cmd.on_frame(0x7FF, b"\x00")
        assert cmd.actuators.bad == 1
    finally:
        stop.set()
        car.shutdown()
        gateway.shutdown()
        reader.join(2.0)
        hub.stop()
    assert not reader.is_alive()


def test_a_moving_car_is_not_over() -> None:
    cmd = BusCommander(VehicleParams(), rest_s=0.1)
    (status,) = _frames({"DV_Status": {"DV_AS_State": float(AsState.FINISHED)}})
    cmd.on_frame(status.arbitration_id, bytes(status.data))
    for t in range(0, 500, 10):
        cmd(t * MS, VehicleState(vx=2.0))
    assert not cmd.over


def test_a_done_car_runs_on_until_its_as_finished_at_most_finish_s() -> None:
    cmd = BusCommander(VehicleParams(), rest_s=0.5, finish_s=3.0)
    st = VehicleState()
    assert cmd.runs_on(10_000 * MS)  # done at 10 s, the AS still DRIVING: on
    (status,) = _frames({"DV_Status": {"DV_AS_State": float(AsState.FINISHED)}})
    cmd.on_frame(status.arbitration_id, bytes(status.data))
    cmd(10_100 * MS, st)
    assert cmd.runs_on(10_100 * MS)
    cmd(10_600 * MS, st)  # at rest 0.5 s with the AS finished: over
    assert cmd.over and not cmd.runs_on(10_600 * MS)
    never = BusCommander(VehicleParams(), finish_s=3.0)  # an AS that never finishes: 3 s, then the run ends
    assert never.runs_on(10_000 * MS) and never.runs_on(12_999 * MS) and not never.runs_on(13_000 * MS)
