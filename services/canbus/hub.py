"""A tiny TCP hub on 127.0.0.1 relaying CAN frames between processes, per channel (never multicast).

Wire format (both directions): records of ``u32 little-endian length`` + body. The first record a client
sends is ``b"H" + channel (utf-8)``; the hub answers ``b"A"`` once the client is registered, so frames sent
by others after that are never missed. Then ``b"F" + frame`` records (see `pack_frame`) flow both ways: the
hub forwards each frame to every *other* client on the same channel, in the order it received them.

Run in a thread with ``CanHub(port=0).start()`` or as a process: ``python -m services.canbus.hub --port P``
(prints ``listening 127.0.0.1:PORT`` once ready).
"""

from __future__ import annotations

import argparse
import ipaddress
import socket
import struct
import sys
import threading
from collections import Counter
from dataclasses import dataclass

import can

_LEN = struct.Struct("<I")
_FRAME = struct.Struct("<BBBxId")  # flags, dlc, data length, pad, arbitration id, timestamp (s)
MAX_RECORD = 1024

F_EXTENDED, F_REMOTE, F_ERROR, F_FD, F_BRS, F_ESI, F_PRESERVE_TS = 1, 2, 4, 8, 16, 32, 128


class NonLoopbackHostError(can.CanInitializationError, ValueError):
    """The hub and its clients only ever talk over the loopback interface."""


class ProtocolError(ValueError):
    """A malformed record on a hub connection."""


def check_loopback(host: str) -> str:
    """Return `host` if it is a loopback address ("localhost" is resolved to 127.0.0.1), else raise."""
    if host == "localhost":
        return "127.0.0.1"
    try:
        if ipaddress.ip_address(host).is_loopback:
            return host
    except ValueError:
        pass
    raise NonLoopbackHostError(f"host {host!r} is not a loopback address; the CAN hub is loopback-only")


def pack_frame(msg: can.Message, preserve_timestamp: bool) -> bytes:
    """A frame record body (without the type byte)."""
    flags = (
        (F_EXTENDED if msg.is_extended_id else 0)
        | (F_REMOTE if msg.is_remote_frame else 0)
        | (F_ERROR if msg.is_error_frame else 0)
        | (F_FD if msg.is_fd else 0)
        | (F_BRS if msg.bitrate_switch else 0)
        | (F_ESI if msg.error_state_indicator else 0)
        | (F_PRESERVE_TS if preserve_timestamp else 0)
    )
    data = bytes(msg.data)
    return _FRAME.pack(flags, msg.dlc, len(data), msg.arbitration_id, msg.timestamp) + data


def unpack_frame(body: bytes, channel: str, rx_time: float) -> can.Message:
    """Inverse of `pack_frame`; the timestamp is the sender's when it asked for it, else `rx_time`."""
    if len(body) < _FRAME.size:
        raise ProtocolError(f"frame record of {len(body)} bytes is too short")
    flags, dlc, n, ident, ts = _FRAME.unpack_from(body)
    data = body[_FRAME.size :]
    if len(data) != n:
        raise ProtocolError(f"frame record says {n} data bytes, carries {len(data)}")
    return can.Message(
        timestamp=ts if flags & F_PRESERVE_TS else rx_time,
        arbitration_id=ident,
        is_extended_id=bool(flags & F_EXTENDED),
        is_remote_frame=bool(flags & F_REMOTE),
        is_error_frame=bool(flags & F_ERROR),
        is_fd=bool(flags & F_FD),
        bitrate_switch=bool(flags & F_BRS),
        error_state_indicator=bool(flags & F_ESI),
        dlc=dlc,
        data=data,
        channel=channel,
        is_rx=True,
        check=False,
    )


def record(body: bytes) -> bytes:
    return _LEN.pack(len(body)) + body


def read_record(sock: socket.socket) -> bytes | None:
    """One record from a blocking socket; None on a clean EOF."""
    head = _recv_exact(sock, _LEN.size)
    if head is None:
        return None
    (n,) = _LEN.unpack(head)
    if n == 0 or n > MAX_RECORD:
        raise ProtocolError(f"record length {n}")
    body = _recv_exact(sock, n)
    if body is None:
        raise ProtocolError("connection closed inside a record")
    return body


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            if buf:
                raise ProtocolError("connection closed inside a record")
            return None
        buf += chunk
    return bytes(buf)


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    channel: str
    lock: threading.Lock


class CanHub:
    """Relays frame records between connected clients of the same channel."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1") -> None:
        self.host = check_loopback(host)
        self._requested_port = port
        self._server: socket.socket | None = None
        self._clients: set[_Client] = set()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()
        self.stats: Counter[str] = Counter()  # frames relayed per channel, protocol errors

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError("hub not started")
        return self._server.getsockname()[1]

    def start(self) -> CanHub:
        srv = socket.create_server((self.host, self._requested_port), reuse_port=False)
        self._server = srv
        t = threading.Thread(target=self._accept_loop, name="can-hub-accept", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def serve_forever(self) -> None:
        if self._server is None:
            self.start()
        self._stopping.wait()

    def stop(self) -> None:
        self._stopping.set()
        if self._server is not None:
            _close(self._server)  # shutdown() wakes the accept() blocked in the accept thread
        with self._lock:
            clients = list(self._clients)
            self._clients.clear()
        for c in clients:
            _close(c.sock)
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self) -> CanHub:
        return self.start() if self._server is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _accept_loop(self) -> None:
        assert self._server is not None
        while not self._stopping.is_set():
            try:
                sock, _ = self._server.accept()
            except OSError:
                return
            if self._stopping.is_set():
                _close(sock)
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            t = threading.Thread(target=self._serve_client, args=(sock,), name="can-hub-client", daemon=True)
            t.start()
            self._threads = [x for x in self._threads if x.is_alive()] + [t]

    def _serve_client(self, sock: socket.socket) -> None:
        client = None
        try:
            hello = read_record(sock)
            if hello is None or hello[:1] != b"H":
                raise ProtocolError("expected a hello record")
            client = _Client(sock, hello[1:].decode("utf-8"), threading.Lock())
            with self._lock:
                self._clients.add(client)
            sock.sendall(record(b"A"))
            while (body := read_record(sock)) is not None:
                if body[:1] != b"F":
                    raise ProtocolError(f"unexpected record type {body[:1]!r}")
                self._relay(client, record(body))
        except (ProtocolError, UnicodeDecodeError):
            self.stats["protocol_errors"] += 1
        except OSError:
            pass
        finally:
            if client is not None:
                with self._lock:
                    self._clients.discard(client)
            _close(sock)

    def _relay(self, src: _Client, rec: bytes) -> None:
        with self._lock:
            targets = [c for c in self._clients if c is not src and c.channel == src.channel]
        self.stats[src.channel] += 1
        for c in targets:
            try:
                with c.lock:
                    c.sock.sendall(rec)
            except OSError:
                with self._lock:
                    self._clients.discard(c)


def _close(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    sock.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.canbus.hub", description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (0: any free port)")
    ap.add_argument("--host", default="127.0.0.1", help="loopback address to bind (only loopback is allowed)")
    args = ap.parse_args(argv)
    try:
        hub = CanHub(port=args.port, host=args.host).start()
    except (NonLoopbackHostError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"listening {hub.host}:{hub.port}", flush=True)
    try:
        hub.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        hub.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
