"""CanDecoder: exact SI values per stream, every bad input counted, never raises."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.gateway.commands import StreamEncoder
from services.gateway.dbc_map import DEFAULT_MAP, load_dbcs
from services.gateway.decoder import CanDecoder, crc8_j1850, frame_crc

DBCS = load_dbcs()
RPM = 2 * math.pi / 60


def make():
    return CanDecoder(DBCS, DEFAULT_MAP), StreamEncoder(DBCS, DEFAULT_MAP)


def test_crc8_j1850_check_value():
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850(b"") == 0x00
    data = bytes([0x3D, 0x02, 0x00, 0x00])
    assert frame_crc(0x110, False, data, 3) == crc8_j1850(b"\x10\x01\x3d\x02\x00")


@pytest.mark.parametrize(
    ("stream", "fields", "expected"),
    [
        (
            "wheels",
            {"omega": [10.0, 10.5, 11.0, 0.0]},
            {"omega": [477 * 0.2 * RPM, 501 * 0.2 * RPM, 525 * 0.2 * RPM, 0.0]},
        ),
        ("steering", {"angle": math.radians(-12.344)}, {"angle": -1234 * 0.01 * math.pi / 180}),
        ("brakes", {"front": 45.678e5, "rear": -0.2e5}, {"front": 4568 * 0.01 * 1e5, "rear": -20 * 0.01 * 1e5}),
        (
            "gnss_time",
            {"week": 2420, "tow_ns": 345_601_000_000_000, "pps_ref": 5, "valid": 1},
            {"week": 2420, "tow_ns": 345_601_000_000_000, "pps_ref": 5, "valid": 1},
        ),
        ("pps", {}, {}),
        (
            "correvit",
            {"vx": 12.3456, "vy": -0.5004, "speed": 12.3557, "angle": math.radians(-2.34)},
            {"vx": 12346 * 0.001, "vy": -500 * 0.001, "speed": 12356 * 0.001, "angle": -23 * 0.1 * math.pi / 180},
        ),
        (
            "correvit_info",
            {"distance": 1234.5678, "state": 2, "quality": 0.87},
            {"distance": 1234568 * 0.001, "state": 2, "quality": 87 * 0.01},
        ),
    ],
)
def test_stream_round_trip_exact(stream, fields, expected):
    dec, enc = make()
    bus, ident, data = enc.encode_stream(stream, fields)
    out = dec.decode(bus, ident, data, 123_456)
    assert (out.stream, out.rx_time_ns, out.bus, out.counter) == (stream, 123_456, bus, 0)
    assert out.fields.keys() == expected.keys()
    for k, v in expected.items():
        assert out.fields[k] == pytest.approx(v, rel=1e-12, abs=0), k
    if stream == "gnss_time":
        assert all(isinstance(v, int) for v in out.fields.values())
    assert dec.counters["decoded"] == 1 and dec.counters[f"rx.{stream}"] == 1


def test_bad_inputs_each_counted():
    dec, _ = make()
    steer = DBCS["vehicle"].get_message_by_name("SteeringAngle")

    def steering_frame(raw_angle: int, counter: int) -> bytes:
        data = bytearray((raw_angle & 0xFFFF).to_bytes(2, "little") + bytes([counter, 0]))
        data[3] = frame_crc(steer.frame_id, False, bytes(data), 3)
        return bytes(data)

    assert dec.decode("vehicle", 0x110, steering_frame(1000, 0), 1).fields["angle"] == pytest.approx(math.radians(10))
    assert dec.decode("vehicle", 0x7AB, b"\x00" * 8, 2) is None  # unknown id
    assert dec.decode("can9", 0x110, steering_frame(1000, 1), 3) is None  # unknown bus
    assert dec.decode("vehicle", 0x110, steering_frame(1000, 1)[:3], 4) is None  # wrong DLC
    assert dec.decode("vehicle", 0x110, steering_frame(5000, 1), 5) is None  # 50 deg > DBC max 45
    bad_crc = bytearray(steering_frame(1000, 1))
    bad_crc[3] ^= 0x01
    assert dec.decode("vehicle", 0x110, bytes(bad_crc), 6) is None  # checksum
    assert dec.decode("vehicle", 0x110, None, 7) is None  # malformed
    assert dec.decode("vehicle", "x", b"", 8) is None  # malformed
    # counter 0 -> 3: frames 1 and 2 lost (the rejected ones above never updated the counter)
    assert dec.decode("vehicle", 0x110, steering_frame(1000, 3), 9).counter == 3
    assert dec.decode("vehicle", 0x110, steering_frame(1000, 3), 10) is None  # repeated counter: stale
    cmd = DBCS["vehicle"].get_message_by_name("DV_Status")
    assert (
        dec.decode(
            "vehicle", cmd.frame_id, cmd.encode({"DV_AS_State": 2, "DV_Status_Counter": 0, "DV_Status_CRC": 0}), 11
        )
        is None
    )  # crc 0 wrong
    c = dec.counters
    assert (c["unknown_id"], c["unknown_bus"], c["wrong_dlc"], c["out_of_range"], c["checksum"]) == (1, 1, 1, 1, 2)
    assert (c["malformed"], c["counter_gap"], c["frames_lost"], c["counter_repeat"]) == (2, 1, 2, 1)
    assert c["frames"] == 11 and c["decoded"] == 2


def test_unmapped_known_message_is_counted():
    dec, _ = make()
    cmd = DBCS["vehicle"].get_message_by_name("DV_Throttle")
    data = bytearray(cmd.encode({"DV_Throttle_Req": 50.0, "DV_Throttle_Counter": 0, "DV_Throttle_CRC": 0}))
    data[3] = frame_crc(cmd.frame_id, False, bytes(data), 3)
    assert dec.decode("vehicle", cmd.frame_id, bytes(data), 1) is None
    assert dec.counters["unmapped"] == 1 and dec.counters["checksum"] == 0


def test_counter_wraps_without_gap():
    dec, enc = make()
    for i in range(40):
        bus, ident, data = enc.encode_stream("correvit", {"vx": 1.0, "vy": 0.0, "speed": 1.0, "angle": 0.0})
        if i != 20:  # one frame lost on the wire
            assert dec.decode(bus, ident, data, i).counter == i % 16
    assert dec.counters["counter_gap"] == 1 and dec.counters["frames_lost"] == 1
    assert dec.counters["decoded"] == 39


KNOWN_IDS = sorted({(bus, m.frame_id) for bus, db in DBCS.items() for m in db.messages})


@settings(max_examples=400, deadline=None)
@given(
    bus=st.sampled_from(["vehicle", "sensors", "can2", ""]),
    ident=st.one_of(st.integers(0, 0x1FFFFFFF), st.sampled_from([i for _, i in KNOWN_IDS])),
    data=st.binary(max_size=64),
    rx=st.integers(-(2**63), 2**63),
)
def test_fuzz_decode_never_raises(bus, ident, data, rx):
    dec, _ = make()
    dec.decode(bus, ident, data, rx)
    c = dec.counters
    outcomes = (
        "decoded",
        "unknown_bus",
        "unknown_id",
        "unmapped",
        "malformed",
        "wrong_dlc",
        "undecodable",
        "out_of_range",
        "checksum",
        "counter_repeat",
    )
    assert c["frames"] == 1 == sum(c[k] for k in outcomes)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(KNOWN_IDS), st.data())
def test_fuzz_right_length_payloads(key, draw):
    dec, _ = make()
    bus, ident = key
    length = DBCS[bus].get_message_by_frame_id(ident).length
    data = draw.draw(st.binary(min_size=length, max_size=length))
    out = dec.decode(bus, ident, data, 0)
    if out is not None:
        assert all(not isinstance(v, float) or math.isfinite(v) for v in out.fields.values())
