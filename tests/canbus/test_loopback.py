"""The fsdloop python-can interface over the loopback TCP hub: in-process and between processes."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from importlib.metadata import entry_points

import can
import pytest

from services.canbus.hub import CanHub, NonLoopbackHostError
from services.canbus.loopback import LoopbackBus
from tests.conftest import spawn, stop, wait_for

N = 1000


def make_frames(n: int = N) -> list[can.Message]:
    return [
        can.Message(
            timestamp=1_000.0 + i * 0.001,
            arbitration_id=(i * 7919) % 0x800 if i % 3 else 0x18FF0000 + i,
            is_extended_id=not i % 3,
            data=bytes((i * 31 + k) & 0xFF for k in range(i % 9)),
        )
        for i in range(n)
    ]


def same(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, a.is_extended_id, bytes(a.data), a.dlc, a.timestamp) == (
        b.arbitration_id,
        b.is_extended_id,
        bytes(b.data),
        b.dlc,
        b.timestamp,
    )


@pytest.fixture
def hub():
    with CanHub(port=0) as h:
        yield h


def test_entry_point_registered(hub):
    assert "fsdloop" in {e.name for e in entry_points(group="can.interface")}
    with can.Bus(channel="can0", interface="fsdloop", port=hub.port) as bus:
        assert isinstance(bus, LoopbackBus)
        assert "can0" in bus.channel_info


def test_two_buses_1000_frames_in_order_exact(hub):
    with LoopbackBus("can0", port=hub.port, preserve_timestamps=True) as tx, LoopbackBus("can0", port=hub.port) as rx:
        sent = make_frames()
        for m in sent:
            tx.send(m)
        got = [rx.recv(5.0) for _ in range(N)]
        assert all(g is not None for g in got)
        assert all(same(s, g) for s, g in zip(sent, got, strict=True))
        assert all(g.channel == "can0" and g.is_rx for g in got)
        assert rx.recv(0.05) is None  # nothing extra
        assert tx.recv(0.05) is None  # own frames not echoed by default


def test_timestamps_set_on_receive_unless_preserved(hub):
    with LoopbackBus("can0", port=hub.port) as tx, LoopbackBus("can0", port=hub.port) as rx:
        before = time.time()
        tx.send(can.Message(timestamp=5.0, arbitration_id=1, data=b"\x01", is_extended_id=False))
        got = rx.recv(5.0)
        assert before <= got.timestamp <= time.time()


def test_channels_are_isolated_and_own_messages(hub):
    with (
        LoopbackBus("can0", port=hub.port, receive_own_messages=True) as a,
        LoopbackBus("can1", port=hub.port) as b,
        LoopbackBus("can0", port=hub.port) as c,
    ):
        a.send(can.Message(arbitration_id=0x10, data=b"\xaa", is_extended_id=False))
        own = a.recv(1.0)
        assert own.arbitration_id == 0x10 and not own.is_rx
        assert c.recv(5.0).data == b"\xaa"
        assert b.recv(0.1) is None


def test_fd_remote_and_error_flags(hub):
    with LoopbackBus("can0", port=hub.port, preserve_timestamps=True) as tx, LoopbackBus("can0", port=hub.port) as rx:
        fd = can.Message(
            timestamp=1.5,
            arbitration_id=0x123,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            data=bytes(range(64)),
        )
        remote = can.Message(timestamp=2.5, arbitration_id=0x55, is_extended_id=False, is_remote_frame=True, dlc=4)
        tx.send(fd)
        tx.send(remote)
        g1, g2 = rx.recv(5.0), rx.recv(5.0)
        assert g1.is_fd and g1.bitrate_switch and bytes(g1.data) == bytes(range(64)) and g1.dlc == 64
        assert g2.is_remote_frame and g2.dlc == 4 and g2.timestamp == 2.5


def test_notifier_with_buffered_reader(hub):
    with LoopbackBus("can0", port=hub.port, preserve_timestamps=True) as tx, LoopbackBus("can0", port=hub.port) as rx:
        reader = can.BufferedReader()
        notifier = can.Notifier(rx, [reader], timeout=0.1)
        try:
            sent = make_frames(200)
            for m in sent:
                tx.send(m)
            got: list[can.Message] = []

            def drained() -> bool:
                while (m := reader.get_message(0.05)) is not None:
                    got.append(m)
                return len(got) >= 200

            wait_for(drained, timeout=20, what="200 frames through the notifier")
        finally:
            notifier.stop()
        assert all(same(s, g) for s, g in zip(sent, got, strict=True))


def test_refuses_non_loopback_hosts():
    with pytest.raises(NonLoopbackHostError):
        LoopbackBus("can0", port=1, host="192.168.1.10")
    with pytest.raises(NonLoopbackHostError):
        can.Bus(channel="can0", interface="fsdloop", port=1, host="example.com")
    with pytest.raises(NonLoopbackHostError):
        CanHub(host="0.0.0.0")


def test_connection_errors_are_can_errors(hub):
    port = hub.port
    with pytest.raises(can.CanInitializationError, match="port"):
        LoopbackBus("can0")
    bus = LoopbackBus("can0", port=port)
    hub.stop()
    with pytest.raises(can.CanOperationError):
        bus.recv(2.0)
    bus.shutdown()
    with pytest.raises(can.CanInitializationError):
        LoopbackBus("can0", port=port, connect_timeout=1.0)


SENDER = textwrap.dedent(
    """
    import sys, can
    sys.path.insert(0, sys.argv[2])
    from tests.canbus.test_loopback import make_frames
    with can.Bus(channel="can1", interface="fsdloop", port=int(sys.argv[1]), preserve_timestamps=True) as bus:
        for m in make_frames():
            bus.send(m)
    print("sent", flush=True)
    """
)


def test_between_processes_via_hub_subprocess(tmp_path):
    from tests.conftest import ROOT

    hub = spawn([sys.executable, "-m", "services.canbus.hub", "--port", "0"], stdout=subprocess.PIPE, text=True)
    try:
        line = hub.stdout.readline()  # "listening 127.0.0.1:PORT", printed once the socket listens
        assert line.startswith("listening 127.0.0.1:"), line
        port = int(line.rsplit(":", 1)[1])
        with can.Bus(channel="can1", interface="fsdloop", port=port) as rx:
            sender = spawn([sys.executable, "-c", SENDER, str(port), str(ROOT)], stdout=subprocess.PIPE, text=True)
            try:
                got: list[can.Message] = []

                def received_all() -> bool:
                    while (m := rx.recv(0.05)) is not None:
                        got.append(m)
                    return len(got) >= N

                wait_for(received_all, timeout=30, what="1000 frames from the sender process")
                assert sender.wait(20) == 0
            finally:
                stop(sender)
            assert rx.recv(0.1) is None
        assert all(same(s, g) for s, g in zip(make_frames(), got, strict=True))
    finally:
        assert stop(hub) is not None
