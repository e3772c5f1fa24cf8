"""Live: CAN hub + the gateway Node (as `fsd service gateway` builds it) on a Zenoh router + the simulator's
CanWire: typed messages arrive on Zenoh; a command on Zenoh goes out on the bus, bytes exact."""

from __future__ import annotations

import math
import threading

import pytest

from schemas import decode, encode, keys
from schemas import messages as m
from services.canbus.hub import CanHub
from services.canbus.loopback import LoopbackBus
from services.common.timebase import NS_PER_S, SIM_EPOCH_NS
from services.gateway.decoder import frame_crc
from services.gateway.service import build
from services.gateway.sources import CanPort
from services.runtime import zsession
from services.runtime.node import Node
from services.sim.wire_can import CanWire
from tests.conftest import wait_for
from tests.gateway.drive import config

N_WHEELS = 20


@pytest.fixture
def hub():
    with CanHub(port=0) as h:
        yield h


def test_gateway_node_live(router: str, hub: CanHub) -> None:
    cfg = config(**{"interfaces.canhub.port": hub.port, "services.gateway.clock_min_samples": 1,
                    "services.gateway.command_allow_list": ["DV_Steer"]})
    core, sources = build(cfg)
    gw_session = zsession.open_client(router)
    node = Node(core, gw_session, sources=sources, health_period_s=0.2)
    client = zsession.open_client(router)
    got: dict[str, list] = {}
    lock = threading.Lock()

    def on_sample(s) -> None:
        key = str(s.key_expr)
        with lock:
            got.setdefault(key, []).append(decode(key, s.payload.to_bytes()))

    def count(key: str) -> int:
        with lock:
            return len(got.get(key, []))

    subs = [client.declare_subscriber(k, on_sample) for k in
            (keys.WHEELS.key(), keys.GNSS_TIME.key(), keys.RAW_CAN.pattern, keys.CAN_TX.pattern,
              keys.HEALTH.key("gateway"))]
    wire = CanWire(cfg)
    listener = LoopbackBus("vehicle", port=hub.port)
    node.start()
    try:
        ports = [p for p in sources if isinstance(p, CanPort)]
        wait_for(lambda: all(p.status.state == 0.0 for p in ports), what="gateway buses joined the hub")
        wire.connect(hub.port)
        wire.pps(0, SIM_EPOCH_NS)
        for i in range(N_WHEELS):
            wire.measurement("wheels", (i + 1) * 10**7, {"omega": [10.0 + i, 20.0, 30.0, 40.0]})
        for f in sorted(wire.drain(), key=lambda f: f.arbitration_id != 0x010 and f.arbitration_id != 0x0A0):
            wire.send(f.bus, f.arbitration_id, f.data)  # PPS, its time label, then the wheel frames
        wait_for(lambda: count(keys.WHEELS.key()) == N_WHEELS, what="wheel speeds on Zenoh")
        with lock:
            wheels = list(got[keys.WHEELS.key()])
            gnss = list(got[keys.GNSS_TIME.key()])
        rpm = 2 * math.pi / 60
        raw_fl = [round(w.omega[0] / rpm / 0.2) for w in wheels]
        assert raw_fl == [round((10.0 + i) / rpm / 0.2) for i in range(N_WHEELS)]
        assert gnss[0].header.stamp == SIM_EPOCH_NS and gnss[0].source == "can"
        stamps = [w.header.stamp for w in wheels]
        assert stamps == sorted(stamps) and SIM_EPOCH_NS < stamps[0] < stamps[-1] < SIM_EPOCH_NS + 10 * NS_PER_S
        assert [w.header.seq for w in wheels] == list(range(N_WHEELS))
        # every frame decoded once, although the node's own raw publications come back to it through Zenoh
        assert core.decoder.counters["rx.wheels"] == N_WHEELS
        wait_for(lambda: count(keys.RAW_CAN.key("vehicle")) >= N_WHEELS + 2, what="raw frames republished")

        # a command on Zenoh -> the allow-listed frame on the bus (the subscription may still be propagating)
        pub = client.declare_publisher(keys.CAN_COMMAND.key("vehicle"))
        cmd = m.CanCommand(bus="vehicle", message="DV_Steer", signals={"DV_Steer_AngleReq": -5.0})

        def command_on_bus():
            pub.put(encode(cmd, keys.CAN_COMMAND.key("vehicle")))
            while (f := listener.recv(0.2)) is not None:  # the listener also hears the simulator's frames
                if f.arbitration_id == 0x181:
                    return f
            return None

        frame = wait_for(command_on_bus, timeout=15, what="command frame on the bus")
        body = bytes(frame.data[:3])
        assert frame.arbitration_id == 0x181 and body[:2] == (-500 & 0xFFFF).to_bytes(2, "little")
        assert frame.data[3] == frame_crc(0x181, False, body + b"\0", 3)
        pub.put(encode(m.CanCommand(bus="vehicle", message="DV_Throttle", signals={"DV_Throttle_Req": 99.0})))

        def health_refusal():
            with lock:
                hs = list(got.get(keys.HEALTH.key("gateway"), []))
            return hs and hs[-1].counts.get("rejected.command.not_allowed") == 1 and hs[-1]
        h = wait_for(health_refusal, what="refusal in health")
        assert h.details["clock.synced"] == 1.0 and h.details["bus.vehicle.state"] == 0.0
        assert h.details["bus.vehicle.sent"] >= 1 and h.details["can.rx.wheels"] == N_WHEELS
        # the node wrote what the core returned, counted it, and published it for the recording
        assert h.counts["command.sent"] >= 1 and "command.send_failed" not in h.counts
        with lock:
            tx = list(got.get(keys.CAN_TX.key("vehicle"), []))
        assert tx and bytes(tx[0].data) == bytes(frame.data) and tx[0].arbitration_id == 0x181
    finally:
        node.stop()
        wire.close()
        listener.shutdown()
        for s in subs:
            s.undeclare()
        client.close()
        gw_session.close()
