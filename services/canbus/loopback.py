"""python-can interface ``fsdloop``: a CAN bus between processes through the loopback TCP hub (`hub.py`).

    can.Bus(channel="can0", interface="fsdloop", port=P)

Frames reach every other bus on the same channel connected to the same hub, in send order, bytes exact.
Receive timestamps are the sender's ``msg.timestamp`` when the *sender* was created with
``preserve_timestamps=True`` (like python-can's virtual bus), else ``clock()`` on receipt (``time.time`` unless
the receiver was created with another ``clock=``, e.g. the simulated time of services/runtime/clock.py).
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from services.canbus.hub import (
    _LEN,
    MAX_RECORD,
    ProtocolError,
    check_loopback,
    pack_frame,
    read_record,
    record,
    unpack_frame,
)


class LoopbackBus(can.BusABC):
    def __init__(
        self,
        channel: str | int = "can0",
        port: int | None = None,
        host: str = "127.0.0.1",
        receive_own_messages: bool = False,
        preserve_timestamps: bool = False,
        connect_timeout: float = 5.0,
        clock: Callable[[], float] | None = None,
        **kwargs: Any,
    ) -> None:
        host = check_loopback(str(host))
        if port is None:
            raise can.CanInitializationError("fsdloop needs port= of a hub (python -m services.canbus.hub)")
        self.channel_info = f"fsdloop {channel} @ {host}:{port}"
        self._channel = str(channel)
        self._own = receive_own_messages
        self._preserve = preserve_timestamps
        self._clock = clock or time.time
        self._own_queue: deque[can.Message] = deque()
        self._send_lock = threading.Lock()
        self._buf = bytearray()
        try:
            sock = socket.create_connection((host, int(port)), timeout=connect_timeout)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.sendall(record(b"H" + self._channel.encode("utf-8")))
            ack = read_record(sock)
        except (OSError, ProtocolError) as exc:
            raise can.CanInitializationError(f"fsdloop: cannot join hub at {host}:{port}: {exc}") from exc
        if ack != b"A":
            sock.close()
            raise can.CanInitializationError(f"fsdloop: hub at {host}:{port} did not acknowledge")
        sock.settimeout(None)
        self._sock = sock
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        body = b"F" + pack_frame(msg, self._preserve)
        try:
            with self._send_lock:
                self._sock.sendall(record(body))
        except OSError as exc:
            raise can.CanOperationError(f"fsdloop send failed: {exc}") from exc
        if self._own:
            own = unpack_frame(body[1:], self._channel, self._clock())
            own.is_rx = False
            self._own_queue.append(own)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._own_queue:
            return self._own_queue.popleft(), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self._parse_one()
            if msg is not None:
                return msg, False
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select([self._sock], [], [], wait)
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"fsdloop: connection lost: {exc}") from exc
            if not ready:
                return None, False
            try:
                chunk = self._sock.recv(65536)
            except OSError as exc:
                raise can.CanOperationError(f"fsdloop: connection lost: {exc}") from exc
            if not chunk:
                raise can.CanOperationError("fsdloop: the hub closed the connection")
            self._buf += chunk

    def _parse_one(self) -> can.Message | None:
        buf = self._buf
        if len(buf) < _LEN.size:
            return None
        (n,) = _LEN.unpack_from(buf)
        if n == 0 or n > MAX_RECORD:
            raise can.CanOperationError(f"fsdloop: bad record length {n} from the hub")
        if len(buf) < _LEN.size + n:
            return None
        body = bytes(buf[_LEN.size : _LEN.size + n])
        del buf[: _LEN.size + n]
        if body[:1] != b"F":
            raise can.CanOperationError(f"fsdloop: unexpected record type {body[:1]!r}")
        try:
            return unpack_frame(body[1:], self._channel, self._clock())
        except (ProtocolError, ValueError) as exc:
            raise can.CanOperationError(f"fsdloop: bad frame from the hub: {exc}") from exc

    def shutdown(self) -> None:
        if not self._is_shutdown:
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._sock.close()
        super().shutdown()
