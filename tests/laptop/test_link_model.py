"""The link model (services/bench/link_model.py) measured with real sockets on 127.0.0.1: delay, jitter bounds,
bandwidth cap, stall and disconnect, each bounded in time."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import pytest

from services.bench.link_model import LinkModel, LinkProfile


class Sink:
    """A TCP server on loopback that keeps (arrival time, bytes) of everything it receives, and echoes it."""

    def __init__(self) -> None:
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.arrivals: list[tuple[float, bytes]] = []
        self.lock = threading.Lock()
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.srv.accept()
            except OSError:
                return
            threading.Thread(target=self._conn, args=(conn,), daemon=True).start()

    def _conn(self, conn: socket.socket) -> None:
        with conn:
            while True:
                try:
                    data = conn.recv(65536)
                except OSError:
                    return
                if not data:
                    return
                with self.lock:
                    self.arrivals.append((time.monotonic(), data))
                conn.sendall(data)

    def received(self) -> bytes:
        with self.lock:
            return b"".join(d for _, d in self.arrivals)

    def close(self) -> None:
        self.srv.close()


@pytest.fixture
def sink() -> Iterator[Sink]:
    s = Sink()
    yield s
    s.close()


def wait(cond, timeout: float, what: str, poll: float = 0.005) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


def connect(link: LinkModel) -> socket.socket:
    c = socket.create_connection(("127.0.0.1", link.port), timeout=5.0)
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return c


def drain(c: socket.socket) -> None:
    try:
        while c.recv(65536):
            pass
    except OSError:
        pass


def one_way_delays(link: LinkModel, sink: Sink, n: int, gap_s: float) -> list[float]:
    """Send n small messages gap_s apart; each one's arrival time at the sink minus its send time."""
    sent: list[float] = []
    with connect(link) as c:
        for i in range(n):
            sent.append(time.monotonic())
            c.sendall(f"m{i:03d};".encode())
            time.sleep(gap_s)
        wait(lambda: sink.received().count(b";") >= n, 5.0, "every message")
    with sink.lock:  # map each message to the arrival of the chunk that completed it
        arrival: dict[int, float] = {}
        text = b""
        for t, d in sink.arrivals:
            text += d
            for i in range(len(arrival), text.count(b";")):
                arrival[i] = t
    return [arrival[i] - sent[i] for i in range(n)]


def test_delay_is_added_once_per_direction(sink: Sink) -> None:
    with LinkModel(("127.0.0.1", sink.port), LinkProfile(delay_s=0.08)) as link:
        delays = one_way_delays(link, sink, 5, 0.01)
    assert all(0.08 <= d < 0.08 + 0.05 for d in delays), delays


def test_jitter_stays_inside_its_bounds_and_varies(sink: Sink) -> None:
    # 50 ms apart, more than twice the jitter: no message waits for its predecessor (TCP order)
    with LinkModel(("127.0.0.1", sink.port), LinkProfile(delay_s=0.05, jitter_s=0.02, seed=3)) as link:
        delays = one_way_delays(link, sink, 30, 0.05)
    assert all(0.03 <= d < 0.07 + 0.03 for d in delays), delays
    assert max(delays) - min(delays) > 0.015, delays  # the jitter shows, not a constant delay


def test_bandwidth_cap_paces_a_bulk_transfer(sink: Sink) -> None:
    data = bytes(range(256)) * 4096  # 1 MiB
    with LinkModel(("127.0.0.1", sink.port), LinkProfile(rate_bps=2e6)) as link, connect(link) as c:
        t0 = time.monotonic()
        threading.Thread(target=c.sendall, args=(data,), daemon=True).start()
        threading.Thread(target=drain, args=(c,), daemon=True).start()  # the echo, or the sink stops reading
        wait(lambda: len(sink.received()) >= len(data), 5.0, "1 MiB through a 2 MB/s link")
        took = time.monotonic() - t0
        assert link.stats.bytes_up == len(data)
    assert sink.received() == data
    # 1.05 MB / 2 MB/s = 0.52 s: never faster (the cap holds); slower by the pacing thread's wake-ups, which a
    # busy 2-core CI machine delays (0.55-0.9 s quiet, 1.63 s measured under load), so only a gross bound above
    assert 0.45 <= took <= 2.5, took


def test_stall_holds_everything_then_delivers_it_in_order(sink: Sink) -> None:
    with LinkModel(("127.0.0.1", sink.port)) as link, connect(link) as c:
        c.sendall(b"before;")
        wait(lambda: sink.received() == b"before;", 2.0, "the first message")
        link.stall(0.6)
        t0 = time.monotonic()
        c.sendall(b"during;")
        time.sleep(0.3)  # the stall's own window: nothing may arrive inside it
        assert sink.received() == b"before;"
        wait(lambda: sink.received() == b"before;during;", 2.0, "the held message")
        assert time.monotonic() - t0 >= 0.55
        assert c.recv(64).startswith(b"before;")  # the echo (the other direction) flows again too


def test_disconnect_resets_connections_and_refuses_new_ones_while_down(sink: Sink) -> None:
    with LinkModel(("127.0.0.1", sink.port)) as link:
        c = connect(link)
        c.sendall(b"x")
        wait(lambda: sink.received() == b"x", 2.0, "a first byte")
        assert c.recv(1) == b"x"
        link.disconnect(down_s=0.5)
        t0 = time.monotonic()
        with pytest.raises((ConnectionResetError, BrokenPipeError)):
            c.settimeout(2.0)
            while c.recv(1):  # a reset, not a silent hang
                pass
            raise ConnectionResetError
        c.close()
        with connect(link) as refused:  # accepted by the kernel, reset by the link while it is down
            refused.settimeout(2.0)
            with pytest.raises(ConnectionResetError):
                if not refused.recv(1):
                    raise ConnectionResetError
        wait(lambda: time.monotonic() - t0 > 0.5, 1.0, "the link to come back")
        with connect(link) as back:
            back.sendall(b"y")
            wait(lambda: sink.received() == b"xy", 2.0, "a byte after the link came back")
        assert link.stats.resets == 2 and link.stats.refused == 1 and link.stats.connections == 2


def test_profile_rejects_nonsense() -> None:
    for bad in ({"delay_s": -1.0}, {"delay_s": 0.01, "jitter_s": 0.02}, {"rate_bps": 0.0}):
        with pytest.raises(ValueError):
            LinkProfile(**bad)
