"""CanWire: the simulator's frames in the car's exact formats, time frames after their PPS edge."""

from __future__ import annotations

import math

import pytest

from services.common.timebase import NS_PER_S, SIM_EPOCH_NS, week_tow
from services.gateway.dbc_map import DEFAULT_MAP, load_dbcs
from services.gateway.decoder import CanDecoder, frame_crc
from services.sim.wire_can import CanWire
from tests.gateway.drive import config


def test_exact_bytes_counter_and_crc():
    w = CanWire(config())
    assert w.measurement("steering", 0, {"angle": math.radians(5.73)})
    assert w.measurement("steering", 10**7, {"angle": math.radians(-1.0)})
    assert not w.measurement("imu", 0, {"accel": [0, 0, 9.8]})
    a, b = w.drain()
    body = (573).to_bytes(2, "little") + b"\x00"
    crc = frame_crc(0x110, False, body + b"\0", 3)
    assert (a.bus, a.arbitration_id, a.data) == ("vehicle", 0x110, body + bytes([crc]))
    assert b.data[:3] == (-100 & 0xFFFF).to_bytes(2, "little") + b"\x01"


def test_pps_then_gnss_time_labelling_it():
    w = CanWire(config(), seed=5)
    dec = CanDecoder(load_dbcs(), DEFAULT_MAP)
    for s in range(20):
        w.pps(s * NS_PER_S, SIM_EPOCH_NS + s * NS_PER_S)
    frames = w.drain()
    pulses = [f for f in frames if f.arbitration_id == 0x010]
    times = [f for f in frames if f.arbitration_id == 0x0A0]
    assert [p.t_ns for p in pulses] == [s * NS_PER_S for s in range(20)]
    for s, (p, t) in enumerate(zip(pulses, times, strict=True)):
        assert 100_000_000 <= t.t_ns - p.t_ns <= 900_000_000
        dp, dt = dec.decode(p.bus, p.arbitration_id, p.data, 0), dec.decode(t.bus, t.arbitration_id, t.data, 0)
        assert dt.fields["pps_ref"] == dp.counter == s % 16
        assert (dt.fields["week"], dt.fields["tow_ns"]) == week_tow(SIM_EPOCH_NS + s * NS_PER_S)
    assert len({t.t_ns - p.t_ns for p, t in zip(pulses, times, strict=True)}) > 10  # delays vary
    assert [f.t_ns for f in frames] == sorted(f.t_ns for f in frames)
    assert dec.counters["frames"] == 40 and dec.counters["decoded"] == 40


def test_saturation_and_correvit_info():
    w = CanWire(config())
    dec = CanDecoder(load_dbcs(), DEFAULT_MAP)
    w.measurement("wheels", 0, {"omega": [-0.04, 1.0, 500.0, 2.0]})  # noise below 0; 500 rad/s > 1638.2 rpm
    for i in range(251):
        w.measurement("correvit", i * 4_000_000, {"vx": 10.0, "vy": 0.0, "speed": 10.0, "angle": 0.0})
    out = [dec.decode(f.bus, f.arbitration_id, f.data, f.t_ns) for f in w.drain()]
    assert all(o is not None for o in out)
    rpm = 2 * math.pi / 60
    assert out[0].fields["omega"][:3] == pytest.approx([0.0, round(1.0 / rpm / 0.2) * 0.2 * rpm, 1638.2 * rpm],
                                                       rel=1e-12, abs=0)
    info = [o for o in out if o.stream == "correvit_info"]
    assert len(info) == 251 and info[-1].fields["distance"] == 10.0  # 1 s at 10 m/s
    assert info[-1].fields["state"] == 0 and info[-1].fields["quality"] == 1.0
