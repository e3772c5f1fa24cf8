"""The live simulator's CAN transport: receive stamps from the host clock or from the simulated DCU clock."""

from __future__ import annotations

import socket
import time

import can
import pytest

from services.runtime import carconfig
from services.runtime.loopback import free_port
from services.sim.live import LiveTransports


def _transports(can_stamps: str) -> LiveTransports:
    config = carconfig.load(overrides={
        "interfaces.canhub.port": free_port(),
        "interfaces.vn300.kind": "udp",
        "interfaces.vn300.udp_port": free_port(socket.SOCK_DGRAM),
        "interfaces.ouster.lidar_port": free_port(socket.SOCK_DGRAM),
        "interfaces.ouster.imu_port": free_port(socket.SOCK_DGRAM),
    })
    return LiveTransports(config, can_stamps)


def _receive_one(t: LiveTransports, rx_time_s: float) -> can.Message:
    bus_name = next(iter(t.buses))
    channel = t.buses[bus_name].channel_info.split()[1]
    with can.Bus(channel=channel, interface="fsdloop", port=t.hub.port) as rx:
        deadline = time.monotonic() + 5.0
        msg = None
        while msg is None and time.monotonic() < deadline:  # the hub registers the receiver asynchronously
            t.write(f"can:{bus_name}", (0x123, b"\x01\x02"), rx_time_s)
            msg = rx.recv(timeout=0.2)
    assert msg is not None, "no frame through the hub within 5 s"
    assert msg.arbitration_id == 0x123 and bytes(msg.data) == b"\x01\x02"
    return msg


def test_simulated_stamps_are_the_dcu_clock_not_the_host_clock() -> None:
    """With simulated stamps a frame carries the receive time the simulator computed: a simulator that falls
    behind real time then cannot skew the gateway's PPS clock fit (`fsd run` uses this)."""
    t = _transports("simulated")
    try:
        msg = _receive_one(t, 1_781_000_000.123456)
    finally:
        t.close()
    assert msg.timestamp == pytest.approx(1_781_000_000.123456, abs=1e-6)


def test_receive_stamps_are_the_receivers_clock() -> None:
    t = _transports("receive")
    try:
        before = time.time()
        msg = _receive_one(t, 12.5)  # ignored: the receiver stamps on receipt, as socketcan does
    finally:
        t.close()
    assert before - 0.01 <= msg.timestamp <= time.time() + 0.01


def test_unknown_stamp_mode_is_refused() -> None:
    with pytest.raises(ValueError, match="can_stamps"):
        _transports("gps")
