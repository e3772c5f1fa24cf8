"""A pit-lane link for tests and benchmarks: a userspace TCP proxy with delay, jitter, a bandwidth cap, stalls
and disconnects (there is no netem here). The laptop's Zenoh session connects to the proxy's port, the proxy to
the car's router.

Each direction of each connection is a pipe: a reader takes up to CHUNK bytes from one socket and gives them a
release time (now + delay + uniform(-jitter, +jitter), never before the previous chunk's: TCP keeps order), a
writer sends them at their release time, no faster than the cap. The pipe holds at most BUFFER bytes and the
proxy's sockets SOCKET_BUFFER each, like a slow link's buffers, so a sender that outruns the link is pushed back
by TCP (the router's queue towards the laptop then fills, as it would on the car). `stall(s)`: nothing is
forwarded for s seconds (what is in flight waits, as on a radio link that fades out); `disconnect(down_s)`:
every connection is reset at once and new ones are refused (reset on accept) for down_s seconds.

    with LinkModel(("127.0.0.1", router_port), LinkProfile(delay_s=0.05, jitter_s=0.02, rate_bps=2e6)) as link:
        connect_to = f"tcp/127.0.0.1:{link.port}"
        link.stall(5.0)
        link.disconnect(down_s=1.0)
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import socket
import threading
import time
from dataclasses import dataclass

CHUNK = 16 * 1024  # bytes read at once
BUFFER = 64 * 1024  # bytes a pipe holds before its reader stops reading (TCP then pushes back)
SOCKET_BUFFER = 64 * 1024  # the proxy's kernel buffers, fixed (loopback autotuning would hold megabytes)
SLICE = 4 * 1024  # bytes written at once under a bandwidth cap (the cap's granularity)


@dataclass(frozen=True, slots=True)
class LinkProfile:
    delay_s: float = 0.0  # one-way delay
    jitter_s: float = 0.0  # +- uniform around the delay
    rate_bps: float | None = None  # bytes per second per direction; None: unlimited
    seed: int = 0

    def __post_init__(self) -> None:
        if self.delay_s < 0 or self.jitter_s < 0 or self.jitter_s > self.delay_s:
            raise ValueError(f"need 0 <= jitter_s <= delay_s, got delay {self.delay_s}, jitter {self.jitter_s}")
        if self.rate_bps is not None and self.rate_bps <= 0:
            raise ValueError(f"rate_bps must be > 0, got {self.rate_bps}")


@dataclass
class LinkStats:
    connections: int = 0  # accepted and forwarded
    refused: int = 0  # reset on accept while the link was down
    resets: int = 0  # connections reset by disconnect()
    bytes_up: int = 0  # laptop -> car
    bytes_down: int = 0  # car -> laptop


class _Pipe:
    """One direction: reader -> (release time, bytes) queue -> writer."""

    def __init__(self, link: LinkModel, src: asyncio.StreamReader, dst: asyncio.StreamWriter, down: bool) -> None:
        self.link, self.src, self.dst, self.down = link, src, dst, down
        self.q: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue(maxsize=max(1, BUFFER // CHUNK))
        self.last_release = 0.0
        self.next_free = 0.0  # when the cap lets the next slice go

    async def read(self) -> None:
        p = self.link.profile
        while data := await self.src.read(CHUNK):
            release = time.monotonic() + p.delay_s + self.link.rng.uniform(-p.jitter_s, p.jitter_s)
            self.last_release = max(release, self.last_release)
            await self.q.put((self.last_release, data))
        await self.q.put(None)  # end of stream: the writer half-closes after the rest

    async def write(self) -> None:
        while (item := await self.q.get()) is not None:
            release, data = item
            await asyncio.sleep(max(0.0, release - time.monotonic()))
            await self.link.flowing.wait()
            await self._send(data)
        with contextlib.suppress(OSError):
            self.dst.write_eof()

    async def _send(self, data: bytes) -> None:
        """Write data, under a cap as slices on an absolute schedule (sleep overheads do not add up)."""
        rate = self.link.profile.rate_bps
        step = SLICE if rate else len(data)
        for i in range(0, len(data), step):
            piece = data[i:i + step]
            if rate:
                self.next_free = max(self.next_free, time.monotonic()) + len(piece) / rate
                await asyncio.sleep(max(0.0, self.next_free - time.monotonic()))
            await self.link.flowing.wait()
            self.link.count(self.down, len(piece))
            self.dst.write(piece)
            await self.dst.drain()


class LinkModel:
    """The proxy, on its own event loop thread; the control methods are thread-safe."""

    def __init__(self, target: tuple[str, int], profile: LinkProfile = LinkProfile(),
                 listen: tuple[str, int] = ("127.0.0.1", 0)) -> None:
        self.target, self.profile, self.listen = target, profile, listen
        self.rng = random.Random(profile.seed)
        self.stats = LinkStats()
        self.port = 0
        self.flowing: asyncio.Event
        self._down_until = 0.0
        self._conns: set[asyncio.StreamWriter] = set()
        self._handlers: set[asyncio.Task] = set()  # one per forwarded connection
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="link-model", daemon=True)
        self._server: asyncio.Server | None = None
        self._stall_handle: asyncio.TimerHandle | None = None

    # --- control (any thread) -------------------------------------------------------------------------------
    def start(self) -> LinkModel:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self._start(), self._loop).result(5.0)
        return self

    def close(self) -> None:
        if not self._thread.is_alive():
            return
        asyncio.run_coroutine_threadsafe(self._close(), self._loop).result(5.0)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        self._loop.close()

    def stall(self, duration_s: float) -> None:
        """Forward nothing for duration_s seconds (in flight data waits; nothing is lost)."""
        self._loop.call_soon_threadsafe(self._stall, duration_s)

    def disconnect(self, down_s: float = 0.0) -> None:
        """Reset every connection now; refuse new ones for down_s seconds."""
        asyncio.run_coroutine_threadsafe(self._disconnect(down_s), self._loop).result(5.0)

    @property
    def stalled(self) -> bool:
        return not self.flowing.is_set()

    def __enter__(self) -> LinkModel:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the loop's side ------------------------------------------------------------------------------------
    def count(self, down: bool, n: int) -> None:
        if down:
            self.stats.bytes_down += n
        else:
            self.stats.bytes_up += n

    async def _start(self) -> None:
        self.flowing = asyncio.Event()
        self.flowing.set()
        self._server = await asyncio.start_server(self._accept, *self.listen)
        self.port = self._server.sockets[0].getsockname()[1]

    async def _close(self) -> None:
        if self._server is not None:
            self._server.close()
        await self._disconnect(0.0)
        self.flowing.set()
        if self._handlers:  # reset connections end their handlers; cancelling them would log a traceback
            await asyncio.wait(list(self._handlers), timeout=2.0)

    def _stall(self, duration_s: float) -> None:
        if self._stall_handle is not None:
            self._stall_handle.cancel()
        self.flowing.clear()
        self._stall_handle = self._loop.call_later(duration_s, self.flowing.set)

    async def _disconnect(self, down_s: float) -> None:
        self._down_until = time.monotonic() + down_s
        for w in list(self._conns):
            self.stats.resets += 1
            _reset(w)
        self._conns.clear()

    async def _accept(self, lr: asyncio.StreamReader, lw: asyncio.StreamWriter) -> None:
        if time.monotonic() < self._down_until:
            self.stats.refused += 1
            _reset(lw)
            return
        try:
            rr, rw = await asyncio.open_connection(*self.target)
        except OSError:
            self.stats.refused += 1
            _reset(lw)
            return
        self.stats.connections += 1
        self._conns.update((lw, rw))
        for w in (lw, rw):
            _small_buffers(w)
        me = asyncio.current_task()
        if me is not None:
            self._handlers.add(me)
        up, down = _Pipe(self, lr, rw, down=False), _Pipe(self, rr, lw, down=True)
        tasks = [asyncio.create_task(c) for c in (up.read(), up.write(), down.read(), down.write())]
        try:
            await asyncio.gather(*tasks)
        except (OSError, asyncio.IncompleteReadError):
            pass
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self._handlers.discard(me)
            for w in (lw, rw):
                self._conns.discard(w)
                _reset(w)


def _small_buffers(w: asyncio.StreamWriter) -> None:
    sock = w.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)


def _reset(w: asyncio.StreamWriter) -> None:
    """Close with a TCP reset (what a peer sees when a link vanishes and comes back), never raising."""
    w.transport.abort()
