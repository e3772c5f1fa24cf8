"""UDP sources of the lidar service (node `Source`s: callable(emit, stop_event), each in its own thread).

Each datagram becomes `RawPacket(source="ouster:PORT", data, rx_time_ns)` on RAW_OUSTER_LIDAR or RAW_OUSTER_IMU,
header.stamp = the receive time on the global base from the runtime clock (services/runtime/clock.py: the host
clock, or the simulator's time with [runtime] clock = "sim"; the core's "receive" clock estimation maps the
packets' own timestamps with it), rx_time_ns = that time as Unix ns (the host's clock with the wall clock).
Binds to the configured host (loopback by default).
"""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Callable

from schemas import Message, keys
from schemas.messages import RawPacket
from services.runtime import clock as runtime_clock

log = logging.getLogger("fsd.lidar")
Emit = Callable[[str, Message], None]
MAX_DATAGRAM = 65535
KEYS = {"lidar": keys.RAW_OUSTER_LIDAR.key(), "imu": keys.RAW_OUSTER_IMU.key()}


class UdpPacketSource:
    """Receives one port's datagrams until stop is set (polls stop every `poll_s`)."""

    def __init__(self, host: str, port: int, kind: str, poll_s: float = 0.2, rcvbuf: int = 8 << 20,
                 clock: runtime_clock.Clock | None = None) -> None:
        if kind not in KEYS:
            raise ValueError(f"kind must be one of {sorted(KEYS)}")
        self.host, self.port, self.kind = host, port, kind
        self.key = KEYS[kind]
        self.name = f"ouster:{port}"
        self.poll_s, self.rcvbuf = poll_s, rcvbuf
        self.received = 0
        self.bound = threading.Event()
        self.clock = clock or runtime_clock.current()

    def __call__(self, emit: Emit, stop: threading.Event) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
            sock.bind((self.host, self.port))
            self.port = sock.getsockname()[1]
            sock.settimeout(self.poll_s)
            self.bound.set()
            while not stop.is_set():
                try:
                    data = sock.recv(MAX_DATAGRAM)
                except TimeoutError:
                    continue
                stamp, rx = runtime_clock.receive_times(self.clock)
                msg = RawPacket(source=self.name, data=data, rx_time_ns=rx)
                msg.header.stamp = stamp
                self.received += 1
                emit(self.key, msg)
        except OSError as e:
            log.error("ouster %s socket on %s:%s failed: %s", self.kind, self.host, self.port, e)
        finally:
            sock.close()
