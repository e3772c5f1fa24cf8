"""CanPort (python-can virtual bus), reconnect with backoff, bus errors counted, and the log-file source."""

from __future__ import annotations

import threading

import can
import pytest

from schemas import keys
from services.gateway.sources import BusWriters, CanPort, LogFileSource
from tests.conftest import wait_for
from tests.gateway.drive import raw


class Collector:
    def __init__(self) -> None:
        self.items: list = []
        self.lock = threading.Lock()

    def __call__(self, key, msg) -> None:
        with self.lock:
            self.items.append((key, msg))


def run_source(src, emit):
    stop = threading.Event()
    t = threading.Thread(target=src, args=(emit, stop), daemon=True)
    t.start()
    return stop, t


def test_port_reads_stamps_counts_errors_and_writes():
    chan = "gw-test-1"
    port = CanPort("vehicle", "virtual", chan, stamp_of=lambda rx: rx + 5)
    got = Collector()
    stop, t = run_source(port, got)
    with can.Bus(interface="virtual", channel=chan, preserve_timestamps=True) as peer:
        wait_for(lambda: port.status.state == 0.0, what="port up")
        peer.send(can.Message(timestamp=1234.5, arbitration_id=0x100, data=b"\x01\x02", is_extended_id=False))
        peer.send(can.Message(timestamp=1234.6, arbitration_id=0x18FF0001, data=b"\x03", is_extended_id=True))
        peer.send(can.Message(timestamp=1234.7, is_error_frame=True))
        wait_for(lambda: len(got.items) == 2 and port.status.snapshot().get("bus.vehicle.error_frames"),
                 what="two frames and an error frame")
        (k1, f1), (_, f2) = got.items
        assert k1 == keys.RAW_CAN.key("vehicle")
        assert (f1.bus, f1.arbitration_id, f1.data, f1.dlc, f1.is_extended) == ("vehicle", 0x100, b"\x01\x02", 2, False)
        assert f1.rx_time_ns == 1_234_500_000_000 and f1.header.stamp == f1.rx_time_ns + 5
        assert f2.is_extended and f2.arbitration_id == 0x18FF0001
        writers, tx = BusWriters({"vehicle": port}), keys.CAN_TX.key("vehicle")
        assert writers.write(tx, raw("vehicle", 0x181, b"\x0c\xfe\x00\x42", 0))
        echo = peer.recv(2.0)
        assert (echo.arbitration_id, bytes(echo.data)) == (0x181, b"\x0c\xfe\x00\x42")
        assert not writers.write(tx, raw("sensors", 0x1, b"", 0))  # no such bus
    stop.set()
    t.join(2)
    assert not t.is_alive()
    snap = port.status.snapshot()
    assert (snap["bus.vehicle.frames"], snap["bus.vehicle.sent"], snap["bus.vehicle.state"]) == (2, 1, -1)
    assert not port.send(raw("vehicle", 0x181, b"\x00", 0))  # bus closed: refused, counted
    assert port.status.snapshot()["bus.vehicle.send_errors"] == 1


class FlakyBus(can.BusABC):
    """Receives one frame, then fails (the bus went away); state ERROR (bus-off)."""

    def __init__(self, channel, **kw) -> None:
        self.n = 0
        super().__init__(channel=channel, **kw)

    @property
    def state(self):
        return can.BusState.ERROR

    def _recv_internal(self, timeout):
        self.n += 1
        if self.n == 1:
            return can.Message(timestamp=1.0, arbitration_id=0x10, data=b"\x00", is_extended_id=False), False
        raise can.CanOperationError("gone")

    def send(self, msg, timeout=None) -> None:
        raise can.CanOperationError("bus-off")


def test_reconnect_with_backoff_and_bus_off():
    attempts = []

    def factory(**kw):
        attempts.append(kw)
        if len(attempts) in (1, 3):
            raise can.CanInitializationError("no such device")
        return FlakyBus(kw["channel"])

    port = CanPort("vehicle", "socketcan", "can0", {"bitrate": 1_000_000}, factory=factory, backoff_s=(0.01, 0.02))
    got = Collector()
    stop, t = run_source(port, got)
    try:
        wait_for(lambda: len(got.items) >= 2, what="frames across a reconnect")
    finally:
        stop.set()
        t.join(2)
    s = port.status.snapshot()
    assert attempts[0] == {"interface": "socketcan", "channel": "can0", "bitrate": 1_000_000}
    assert s["bus.vehicle.connect_errors"] >= 2 and s["bus.vehicle.recv_errors"] >= 1
    assert s["bus.vehicle.reconnects"] >= 1 and s["bus.vehicle.bus_off"] >= 1
    assert "connect_errors" in port.status.last_error or "recv_errors" in port.status.last_error


T0, T0_NS = 1_780_315_200.0, 1_780_315_200 * 10**9  # whole second: BLF keeps the start to the millisecond


@pytest.mark.parametrize("ext", ["log", "blf"])
def test_log_file_source_maps_channels(tmp_path, ext):
    path = tmp_path / f"cap.{ext}"
    writer = can.Logger(str(path))
    for i, ch in enumerate(["can0", "can1", "can0", "can7"]):
        writer.on_message_received(can.Message(timestamp=T0 + i * 0.01, arbitration_id=0x100 + i,
                                               data=bytes([i]), channel=ch, is_extended_id=False))
    writer.stop()
    src = LogFileSource(path, {"vehicle", "sensors"}, {"can0": "vehicle", "can1": "sensors"}, speed=0.0)
    got = Collector()
    src(got, threading.Event())
    assert src.done.is_set()
    assert [(k, f.arbitration_id, f.rx_time_ns) for k, f in got.items] == [
        ("fsd/raw/can/vehicle", 0x100, T0_NS),
        ("fsd/raw/can/sensors", 0x101, T0_NS + 10_000_000),
        ("fsd/raw/can/vehicle", 0x102, T0_NS + 20_000_000),
    ]
    assert src.status.snapshot()["bus.log.unknown_channel"] == 1
    missing = LogFileSource(tmp_path / "nope.log", {"vehicle"})
    missing(got, threading.Event())
    assert missing.status.snapshot()["bus.log.open_errors"] == 1
