"""The runtime clock (services/runtime/clock.py): the simulated-time clock's logic fed with (wall, sim) pairs,
its file fast path, the lidar's "receive" clock estimation on its stamps, and the receivers that use it."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest

from services.common.timebase import NS_PER_S, gps_to_unix_ns, unix_to_gps_ns
from services.lidar.timing import ClockMap, ClockParams
from services.runtime import carconfig
from services.runtime import clock as rc
from services.runtime.clock import ClockFile, ClockFileReader, SimClock, WallClock
from tests.conftest import wait_for

MS = 1_000_000
P = 5 * MS  # the simulator's clock period
T0 = 1_400_000_000 * NS_PER_S  # a simulated GPS time


def test_no_time_before_the_first_clock_message_then_exact_at_a_tick() -> None:
    c = SimClock(period_ns=P)
    assert c.now_ns(wall_ns=10**9) == 0 and not c.ready
    c.update(T0, wall_ns=10**9)
    assert c.now_ns(wall_ns=10**9) == T0 and c.ready


def test_extrapolates_at_the_measured_rate_and_never_leads_by_more_than_a_period() -> None:
    c = SimClock(period_ns=P)
    wall = 10**9
    for k in range(20):  # the simulator at half real time: 5 ms simulated every 10 ms wall
        c.update(T0 + k * P, wall_ns=wall + k * 2 * P)
    assert c.rate == pytest.approx(0.5)
    newest, at = T0 + 19 * P, wall + 19 * 2 * P
    assert c.now_ns(wall_ns=at + 4 * MS) == newest + 2 * MS  # 4 ms wall at 0.5 = 2 ms simulated
    assert c.now_ns(wall_ns=at + 9 * MS) == newest + 4_500_000
    assert c.now_ns(wall_ns=at + 500 * MS) == newest + P  # the simulator stalled: the clock waits at +1 period


def test_monotone_and_bounded_lead_on_a_jittery_lagging_simulator() -> None:
    rng = np.random.default_rng(3)
    c = SimClock(period_ns=P)
    wall, sim, last = 10**9, T0, 0
    for _ in range(3000):
        # 5 ms simulated in 1-40 ms wall (a LiDAR sweep now and then), delivered 0-3 ms late, sometimes
        # two at once
        wall += int(rng.uniform(1, 12) * MS) if rng.random() > 0.05 else 40 * MS
        sim += P
        arrive = wall + int(rng.uniform(0, 3) * MS)
        for q in np.sort(rng.uniform(wall - 12 * MS, arrive, 3)).astype(np.int64):
            v = c.now_ns(wall_ns=int(q))
            assert v >= last, "the clock went backwards"
            assert v <= c.newest_ns + P, "the clock ran more than one period past the newest value"
            last = v
        c.update(sim, wall_ns=arrive)
    assert c.ticks == 3000 and c.stale == 0


def test_follows_rate_changes() -> None:
    c = SimClock(period_ns=P)
    wall, sim = 10**9, T0
    for rate in (0.5, 2.0, 0.25):
        for _ in range(40):
            wall += int(P / rate)
            sim += P
            c.update(sim, wall_ns=wall)
        assert c.rate == pytest.approx(rate, rel=1e-6)
        assert c.now_ns(wall_ns=wall + int(1 * MS / rate)) == sim + 1 * MS


def test_stale_messages_are_ignored_and_a_jump_back_starts_a_new_timeline() -> None:
    c = SimClock(period_ns=P)
    c.update(T0, wall_ns=10**9)
    c.update(T0 + P, wall_ns=10**9 + P)
    c.update(T0, wall_ns=10**9 + 2 * P)  # a duplicate / reordered message
    assert c.stale == 1 and c.newest_ns == T0 + P
    c.update(T0 - 60 * NS_PER_S, wall_ns=10**9 + 3 * P)  # a replay from the start
    assert c.resets == 1 and c.now_ns(wall_ns=10**9 + 3 * P) == T0 - 60 * NS_PER_S


def test_clock_file_round_trip_and_the_sim_clock_reads_it(tmp_path) -> None:
    path = tmp_path / "sim.clock"
    reader = ClockFileReader(path, retry_s=0.0)
    assert reader.read() is None  # no file yet
    w = ClockFile(path)
    assert reader.read(force=True) is None  # no value yet
    w.write(T0, 123_456, P)
    assert reader.read() == (1, T0, 123_456, P)
    # a writer preempted halfway through the next value: readers still get the newest complete one
    off = ClockFile._HEAD.size + (2 % 2) * ClockFile._SLOT.size
    w._mm[off:off + 8] = (2).to_bytes(8, "little")
    assert reader.read() == (1, T0, 123_456, P)
    w.write(T0, 123_456, P)  # (finishes it)
    c = SimClock(period_ns=P, file=path)
    w.write(T0 + P, 10**9, P)
    assert c.now_ns(wall_ns=10**9) == T0 + P  # the file's value, at the wall time the simulator wrote it
    assert c.follows_file
    w.close()
    w2 = ClockFile(path)  # a restarted simulator carries the sequence on: readers see its first value
    w2.write(T0 + 2 * P, 10**9 + 2 * P, P)
    assert c.now_ns(wall_ns=10**9 + 2 * P) == T0 + 2 * P
    w2.close()


class _Sim:
    """A lagging, jittery live simulator seen by one receiver: clock ticks every P with their wall times,
    Ouster IMU packets every 10 ms and a sweep's packets at each 100 ms; what the receiver's SimClock stamps
    each packet with, and the packet's newest sensor time (the true clock: offset + drift)."""

    OFFSET_NS = 12_500 * MS  # sensor - global at REF
    DRIFT_PPM = -30.0
    REF = T0

    def sensor(self, t: np.ndarray | int) -> np.ndarray:
        t = np.asarray(t, dtype=np.int64)
        return t + self.OFFSET_NS + np.rint((t - self.REF) * self.DRIFT_PPM * 1e-6).astype(np.int64)

    def true_offset(self, t: int) -> float:
        return float(t - self.sensor(t))  # global - sensor

    def run(self, clock: SimClock, seconds: float, clock_delay_ms: tuple[float, float], file: bool,
            seed: int = 0) -> tuple[ClockMap, int]:
        rng = np.random.default_rng(seed)
        cm = ClockMap(ClockParams(mode="receive", window_s=2.0))
        wall, sim = 10**9, T0
        for k in range(int(seconds * NS_PER_S / P)):
            # the simulator computes the next 5 ms: 4-16 ms wall (x0.3-1.2), a 30-60 ms ray cast every 100 ms
            sweep = k % 20 == 0
            wall += int(rng.uniform(30, 60) * MS) if sweep else int(rng.uniform(4, 16) * MS)
            sim = T0 + k * P
            if file:  # written before the data, with its exact wall time
                clock.update(sim, wall_ns=wall, period_ns=P)
                tick_at = None
            else:  # over Zenoh, crossing the router: arrives late
                tick_at = wall + int(rng.uniform(*clock_delay_ms) * MS)
            sends: list[tuple[int, int]] = [(sim, int(self.sensor(sim)))]  # the IMU packet at the tick
            if sweep and k:
                cols = sim - 100 * MS + np.arange(1024) * (100 * MS // 1024)  # the sweep just completed
                sends += [(sim + i * 1000, int(self.sensor(cols[16 * i + 15]))) for i in range(64)]
            for i, (_, sensor_ns) in enumerate(sends):
                arrive = wall + int(rng.uniform(0.05, 0.3) * MS) + i * 2000  # UDP straight to the receiver
                if tick_at is not None and tick_at <= arrive:
                    clock.update(sim, wall_ns=tick_at, period_ns=P)
                    tick_at = None
                cm.observe(clock.now_ns(wall_ns=arrive), sensor_ns)
            if tick_at is not None:
                clock.update(sim, wall_ns=tick_at, period_ns=P)
        return cm, sim


@pytest.mark.parametrize("file", [True, False], ids=["clock file", "zenoh, clock ahead of the data"])
def test_lidar_receive_clock_recovers_the_true_offset_on_sim_clock_stamps(file: bool) -> None:
    """The lidar's own clock estimation ("receive": windowed minimum of receive stamp - sensor stamp) on
    receive stamps from the simulated-time clock of a simulator running at a varying 0.3-1.2x real time: the
    true offset within 1 ms, from above (the stamps stay after the packets left; the window's minimum lags the
    sensor's 30 ppm drift by up to 60 us)."""
    sim = _Sim()
    clock = SimClock(period_ns=P)
    cm, t_end = sim.run(clock, seconds=12.0, clock_delay_ms=(-3.0, -0.5), file=file)  # ticks before the data
    err_ms = (cm.offset_ns - sim.true_offset(t_end)) / MS
    assert -0.1 <= err_ms < 1.0, err_ms


def test_a_clock_that_crosses_the_router_after_the_data_makes_stamps_early() -> None:
    """Why `fsd run` adds the clock file: when the UDP packets overtake the clock messages (an overloaded
    router), the minimum picks the most delayed clock and the offset comes out early by about that delay."""
    sim = _Sim()
    cm, t_end = sim.run(SimClock(period_ns=P), seconds=6.0, clock_delay_ms=(0.5, 30.0), file=False)
    err_ms = (cm.offset_ns - sim.true_offset(t_end)) / MS
    assert err_ms < -1.0


# --- the mode and the receivers ---------------------------------------------------------------------------


def test_mode_from_config_is_validated() -> None:
    assert rc.mode_from_config(carconfig.load()) == "wall"
    assert rc.from_config(carconfig.load(overrides={"runtime.clock": "sim"})).name == "sim"
    with pytest.raises(carconfig.ConfigError, match=r"runtime\.clock"):
        carconfig.load(overrides={"runtime.clock": "gps"})
    assert WallClock().details() == {"sim_time": 0.0}


class _FixedClock:
    name = "sim"

    def __init__(self, t: int) -> None:
        self.t = t

    def now_ns(self) -> int:
        return self.t

    def details(self) -> dict[str, float]:
        return {}

    def attach(self, session: object) -> None:
        pass


def test_receive_stamp_falls_back_to_the_wall_clock_before_the_first_tick() -> None:
    wall = unix_to_gps_ns(__import__("time").time_ns())
    assert abs(rc.receive_stamp(_FixedClock(0)) - wall) < 5 * NS_PER_S
    assert rc.receive_stamp(_FixedClock(T0)) == T0
    assert rc.unix_seconds(_FixedClock(T0))() == pytest.approx(gps_to_unix_ns(T0) / NS_PER_S)


def test_lidar_and_ins_sources_stamp_with_their_clock() -> None:
    from services.ins.sources import raw_packet
    from services.lidar.sources import UdpPacketSource

    msg = raw_packet("vn300:test", b"\xfa", _FixedClock(T0))
    assert msg.header.stamp == T0 and msg.rx_time_ns == gps_to_unix_ns(T0)
    src = UdpPacketSource("127.0.0.1", 0, "imu", poll_s=0.05, clock=_FixedClock(T0 + 7))
    got: list = []
    stop = threading.Event()
    th = threading.Thread(target=src, args=(lambda k, m: got.append(m), stop), daemon=True)
    th.start()
    try:
        wait_for(src.bound.is_set, timeout=5, what="bound")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            wait_for(lambda: s.sendto(b"x" * 48, ("127.0.0.1", src.port)) and got, timeout=5, what="a datagram")
    finally:
        stop.set()
        th.join(2)
    assert got[0].header.stamp == T0 + 7 and got[0].rx_time_ns == gps_to_unix_ns(T0 + 7)


def test_can_receive_time_without_an_interface_stamp_is_the_runtime_clock() -> None:
    import can

    from services.gateway.sources import to_frame

    f = to_frame(can.Message(timestamp=0.0, arbitration_id=0x10, data=b"\x01"), "vehicle", None,
                 clock=_FixedClock(T0))
    assert f.rx_time_ns == gps_to_unix_ns(T0)
    f = to_frame(can.Message(timestamp=1_700_000_000.5, arbitration_id=0x10, data=b"\x01"), "vehicle", None,
                 clock=_FixedClock(T0))
    assert f.rx_time_ns == 1_700_000_000_500_000_000
