"""The ins service live on the runtime: UDP source -> Node -> Zenoh (raw bytes and decoded keys, health)."""

from __future__ import annotations

import threading

from schemas import decode, keys
from services.ins.core import IMU_KEY, InsCore
from services.ins.sources import RAW_KEY, UdpSource
from services.runtime import zsession
from services.runtime.node import Node
from services.sim.wire_vn300 import UdpWriter
from tests.conftest import wait_for
from tests.ins.ins_packets import MS, T0, imu_packet
from tests.ins.test_ins_sources import _free_udp_port


def test_node_publishes_raw_and_imu(router: str) -> None:
    src = UdpSource(_free_udp_port())
    node_session, sub_session = zsession.open_client(router), zsession.open_client(router)
    got: dict[str, list] = {RAW_KEY: [], IMU_KEY: [], "health": []}
    lock = threading.Lock()

    def on(sample) -> None:
        key = str(sample.key_expr)
        msg = decode(key, sample.payload.to_bytes())
        with lock:
            got["health" if key.startswith("fsd/health/") else key].append(msg)

    for k in (RAW_KEY, IMU_KEY, keys.HEALTH.key(service="ins")):
        sub_session.declare_subscriber(k, on)
    node = Node(InsCore(), node_session, [src], health_period_s=0.2, block=True)
    node.start()
    try:
        assert src.bound.wait(5.0)
        with UdpWriter(src.port) as w:
            for k in range(50):
                w.write(imu_packet(t=T0 + k * MS) + (b"$VNRRG,01,VN-300*XX\r\n" if k == 10 else b""))
            wait_for(lambda: len(got[IMU_KEY]) >= 50, timeout=10, what="50 imu messages")

        def healthy():
            with lock:
                h = got["health"][-1] if got["health"] else None
            return h if h and h.details.get("packets") == 50 else None

        h = wait_for(healthy, timeout=10, what="health with parser counters")
        assert h.details["ascii_messages"] == 1 and h.counts.get("rejected", 0) == 0
        # the node feeds its source's chunks to the core and does not hear its own raw publication back
        assert h.counts.get("duplicate_raw", 0) == 0 and h.counts["received"] == 50
        with lock:
            assert [m.header.stamp for m in got[IMU_KEY]] == [T0 + k * MS for k in range(50)]
            assert [m.header.seq for m in got[IMU_KEY]] == list(range(50))
            assert len(got[RAW_KEY]) == 50 and got[RAW_KEY][0].source == f"vn300:udp:{src.port}"
    finally:
        node.stop()
        node_session.close()
        sub_session.close()
