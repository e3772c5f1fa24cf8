"""Simulator wire -> ins core round trip (values back within float32 rounding), and the wire's transports."""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from services.common.geodesy import EnuFrame
from services.common.timebase import NS_PER_S, SIM_EPOCH_NS
from services.ins.core import ENU_REF_KEY, GNSS_KEYS, GNSS_TIME_KEY, HEADING_KEY, IMU_KEY, INS_KEY, InsCore
from services.ins.vn300_binary import Vn300Parser
from services.ins.vn300_outputs import OUTPUTS
from services.runtime.carconfig import rpy_matrix
from services.sim.wire_vn300 import GnssAntennaFix, PtyWriter, UdpWriter, Vn300Wire
from tests.ins.ins_packets import feed, of_key

F32 = 2.0**-23  # float32 relative rounding (one ulp at 1.0, twice the half-ulp bound)
LAT0, LON0 = math.radians(47.9), math.radians(11.3)


def _close_f32(got, want) -> None:
    want = np.asarray(want, dtype=float)
    np.testing.assert_allclose(got, want, rtol=F32, atol=1e-30)


def _angle_close(a: float, b: float, tol: float) -> None:
    assert abs(math.remainder(a - b, 2 * math.pi)) <= tol


@pytest.mark.parametrize("mount_rpy", [(0.0, 0.0, 0.0), (0.05, -0.03, 2.5)])
def test_round_trip_reproduces_the_inputs(mount_rpy):
    rng = np.random.default_rng(42)
    rot = rpy_matrix(*mount_rpy)
    wire, core = Vn300Wire(imu_rotation=rot), InsCore(imu_rotation=rot)
    frame = EnuFrame(LAT0, LON0, 600.0)
    t = SIM_EPOCH_NS
    for k in range(30):
        t += NS_PER_S // 10 + int(rng.integers(0, 1000))
        accel = rng.normal(0, 5, 3) + np.array([0, 0, 9.81])
        gyro, mag = rng.normal(0, 1, 3), rng.normal(0, 4e-5, 3)
        temp, pres = float(rng.uniform(10, 40)), float(rng.uniform(9e4, 1.05e5))
        out = feed(core, wire.imu(t, accel, gyro, mag, temp, pres))
        (imu,) = of_key(out, IMU_KEY)
        assert imu.header.stamp == t
        # the core rotates back with float64 after float32 rounding in the sensor frame: one ulp of |v| per axis
        for got, want in ((imu.accel, accel), (imu.gyro, gyro), (imu.mag, mag)):
            np.testing.assert_allclose(got, want, rtol=0, atol=2 * F32 * np.abs(want).max())
        assert imu.temperature == pytest.approx(temp, rel=F32)

        enu = rng.uniform(-200, 200, 3)
        lat, lon, alt = frame.to_lla(*enu).tolist()
        heading, pitch, roll = (float(v) for v in rng.uniform([-math.pi, -0.2, -0.2], [math.pi, 0.2, 0.2]))
        vel = rng.normal(0, 10, 3)
        (ins,) = of_key(feed(core, wire.ins(t, lat, lon, alt, heading, pitch, roll, vel, 0.04, 0.02)), INS_KEY)
        assert (ins.lat, ins.lon) == pytest.approx((lat, lon), abs=1e-15) and ins.alt == alt
        _angle_close(math.pi / 2 - ins.ypr[0], heading, 180 * F32 * math.pi / 180)
        _close_f32(ins.ypr[1:], [pitch, roll])
        _close_f32(ins.vel_ned, vel)
        _close_f32([ins.pos_u, ins.vel_u], [0.04, 0.02])

        fix_t = t - 40_000_000
        std = rng.uniform(0.01, 3, 3)
        f1 = GnssAntennaFix(fix_t, lat, lon, alt, vel, std, fix=3 + (k % 2) * 5, num_sats=int(8 + k % 5))
        f2 = GnssAntennaFix(fix_t, *frame.to_lla(*(enu + np.array([1.0, 0.0, 0.0]))).tolist(), vel, std)
        h_std = float(rng.uniform(0.001, 0.05))
        out = feed(core, wire.gnss(t, f1, f2, heading, h_std))
        (g1,), (g2,), (h,) = of_key(out, GNSS_KEYS[1]), of_key(out, GNSS_KEYS[2]), of_key(out, HEADING_KEY)
        assert g1.header.stamp == g2.header.stamp == fix_t and g1.fix == f1.fix and g1.num_sats == f1.num_sats
        assert (g1.lat, g1.lon, g1.alt) == pytest.approx((lat, lon, alt), abs=1e-15)
        _close_f32(g1.pos_std, std)
        _close_f32(g1.vel_ned, vel)
        if k == 0:  # p_ref = this first 3D fix of antenna 1
            assert of_key(out, ENU_REF_KEY)[0].lat == lat
            ref = EnuFrame(lat, lon, alt)
        np.testing.assert_allclose(g2.enu - g1.enu, ref.to_enu(f2.lat, f2.lon, f2.alt) - ref.to_enu(lat, lon, alt),
                                   atol=1e-6)
        _angle_close(h.heading, heading, 180 * F32 * math.pi / 180)
        assert h.std == pytest.approx(h_std, rel=F32) and h.header.stamp == t
    assert core.counts["rejected"] == 0


def test_wire_layouts_are_the_configured_outputs():
    wire = Vn300Wire()
    t = SIM_EPOCH_NS
    fx = GnssAntennaFix(t, LAT0, LON0, 500.0, (0, 0, 0), (1, 1, 2))
    pkts = [wire.imu(t, (0, 0, 9.8), (0, 0, 0), (0, 0, 0)), wire.ins(t, LAT0, LON0, 500.0, 0, 0, 0, (0, 0, 0), 1, 1),
            wire.gnss(t, fx, fx, 0.0, 0.01)]
    parsed = Vn300Parser().feed(b"".join(pkts))
    assert [tuple(p.fields) for p in parsed] == [tuple(sorted(o.keys, key=_order)) for o in OUTPUTS]
    # sync + groups + masks + fields + CRC: 1+1+4+(8+24+12+4+4)+2, 1+1+4+(8+12+24+12+2+4+4)+2,
    # 1+1+8+(8+2*(8+2+1+1+24+12+12)+12+12)+2 -> 79,240 B/s at 800/400/10 Hz, 86 % of 921,600 baud 8N1
    assert [len(p) for p in pkts] == [60, 74, 164]


def _order(k: tuple[str, str]) -> tuple[int, int]:
    from services.ins.vn300_fields import FIELD_BY_KEY, GROUP_BY_NAME

    return GROUP_BY_NAME[k[0]].number, FIELD_BY_KEY[k].number


def test_gnss_time_from_the_wire():
    wire, core = Vn300Wire(), InsCore()
    t = SIM_EPOCH_NS  # a whole second
    fx = GnssAntennaFix(t + 250_000_000, LAT0, LON0, 500.0, (0, 0, 0), (1, 1, 2))
    (gt,) = of_key(feed(core, wire.gnss(t + 270_000_000, fx, fx, 0.0, 0.01)), GNSS_TIME_KEY)
    assert gt.header.stamp == t and gt.week * 604_800 * NS_PER_S + gt.tow_ns == t


def test_pty_writer_never_blocks_without_reader(tmp_path):
    link = tmp_path / "vn300"
    with PtyWriter(link) as w:
        assert link.is_symlink() and str(link.resolve()).startswith("/dev/pts/")
        total = sum(w.write(b"\xfa" * 10_000) for _ in range(200))
        assert total == w.written and w.written + w.dropped == 2_000_000 and w.dropped > 0
        assert w.read(0.0) == b""
    assert not link.exists()


def test_udp_writer_loopback_only_and_delivers():
    with pytest.raises(ValueError):
        UdpWriter(7510, host="192.0.2.1")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    try:
        with UdpWriter(rx.getsockname()[1]) as w:
            pkt = Vn300Wire().imu(SIM_EPOCH_NS, (0, 0, 9.8), (0, 0, 0), (0, 0, 0))
            assert w.write(pkt) == len(pkt)
            assert rx.recv(65535) == pkt
    finally:
        rx.close()
