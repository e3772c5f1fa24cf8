"""Encoder <-> parser round trips (hypothesis) and the field table against protocols.md."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.ins.vn300_binary import Vn300Parser, decode_packet, packet_si
from services.ins.vn300_encode import Vn300EncodeError, encode_packet, from_si
from services.ins.vn300_fields import FIELD_BY_KEY, GROUP_BY_NAME, field_spec, layout_header

# Field sizes as listed in reference/protocols.md section 1 (variable-length fields left out).
DOC_SIZES = {
    "common": [8, 8, 8, 12, 16, 12, 24, 12, 12, 24, 20, 28, 2, 4, 8],
    "time": [8, 8, 8, 2, 8, 8, 8, 4, 4, 1],
    "imu": [2, 12, 12, 12, 4, 4, 16, 12, 12, 12, 12, 2],
    "gnss1": {0: 8, 1: 8, 2: 2, 3: 1, 4: 1, 5: 24, 6: 24, 7: 12, 8: 12, 9: 12, 10: 4, 11: 4, 12: 2, 13: 28,
              17: 2, 18: 8},
    "attitude": {0: 2, 1: 12, 2: 16, 3: 36, 4: 12, 5: 12, 6: 12, 7: 12, 8: 12, 12: 12, 13: 4},
    "ins": [2, 24, 24, 12, 12, 12, 12, 12, 12, 4, 4],
}  # fmt: skip


def test_field_sizes_match_reference() -> None:
    for group, sizes in DOC_SIZES.items():
        table = sizes if isinstance(sizes, dict) else dict(enumerate(sizes))
        fixed = {n: s.size for n, s in GROUP_BY_NAME[group].fields.items() if s.var is None}
        assert fixed == table, group
    for g in ("gnss1", "gnss2", "gnss3"):
        fields = GROUP_BY_NAME[g].fields
        assert fields[14].name == "sat_info" and fields[16].name == "raw_meas" and 15 not in fields
    assert {g.name: g.number for g in GROUP_BY_NAME.values()} == {
        "common": 0, "time": 1, "imu": 2, "gnss1": 3, "attitude": 4, "ins": 5, "gnss2": 6, "gnss3": 12,
    }  # fmt: skip


def test_extension_header_layout() -> None:
    header, order = layout_header([("gnss3", "raw_meas"), ("common", "time_startup")])
    # groups: 0x81 (Common + "another byte"), 0x10 (group 12); masks: 0x0001, 0x8000 (ext) + 0x0001 (field 16)
    assert header == bytes.fromhex("8110010000800100")
    assert [s.key for s in order] == [("common", "time_startup"), ("gnss3", "raw_meas")]


def test_variable_fields_round_trip_and_si() -> None:
    sats = ((0, 5, 3, 42, 7, 45, 180), (2, 11, 1, 38, 6, -3, -90))
    meas = ((0, 5, 0, 1, -7, 42, 3, 2.1e7, 1.1e8, -1234.5),)
    raw = encode_packet({("gnss2", "sat_info"): sats, ("gnss2", "raw_meas"): (345600.25, 2360, meas)})
    assert len(raw) == 1 + 1 + 2 * 2 + (2 + 8 * 2) + (12 + 28) + 2
    pkt = decode_packet(raw)
    assert pkt.fields[("gnss2", "sat_info")] == sats
    assert pkt.fields[("gnss2", "raw_meas")] == (345600.25, 2360, meas)
    si = packet_si(pkt)
    assert si["gnss2.sat_info"][1]["el"] == pytest.approx(math.radians(-3))
    assert si["gnss2.sat_info"][1]["az"] == pytest.approx(math.radians(-90))
    assert si["gnss2.raw_meas"]["tow"] == 345_600_250_000_000
    assert si["gnss2.raw_meas"]["meas"][0]["doppler"] == -1234.5


def test_si_names_for_compound_fields() -> None:
    pkt = decode_packet(
        encode_packet(
            {
                ("common", "imu"): (1, 2, 3, 0.1, 0.2, 0.3),
                ("common", "delta_theta_vel"): (0.0025, 1.0, 2.0, 3.0, 0.5, 0.25, 0.125),
                ("gnss1", "time_info"): (3, 18),
            }
        )
    )
    si = packet_si(pkt)
    assert si["common.uncomp_accel"] == [1.0, 2.0, 3.0]
    assert si["common.uncomp_gyro"] == pytest.approx([0.1, 0.2, 0.3], rel=1e-7)
    assert si["common.delta_time"] == 2_500_000  # 2.5 ms (float32 of 0.0025 rounds to it)
    assert si["common.delta_theta"] == pytest.approx([math.radians(v) for v in (1, 2, 3)])
    assert si["common.delta_vel"] == [0.5, 0.25, 0.125]
    assert (si["gnss1.time_status"], si["gnss1.leap_seconds"]) == (3, 18)


def test_from_si_inverts_the_si_view() -> None:
    assert from_si(field_spec("attitude", "yaw_pitch_roll"), [math.pi, 0.0, -math.pi / 2]) == pytest.approx(
        (180.0, 0.0, -90.0)
    )
    assert from_si(field_spec("imu", "pres"), 101325.0) == pytest.approx(101.325)
    assert from_si(field_spec("common", "time_startup"), 7) == 7  # ns stays ns


@pytest.mark.parametrize(
    "fields",
    [
        {},
        {("imu", "nope"): 1.0},
        {("imu", "temp"): (1.0, 2.0)},
        {("imu", "uncomp_accel"): (1.0, 2.0)},
        {("time", "gps_week"): 70000},
        {("time", "gps_week"): "x"},
        {("gnss1", "sat_info"): ((1, 2, 3),)},
        {("gnss1", "raw_meas"): 5},
        {("gnss1", "sat_info"): tuple((0, 1, 0, 40, 7, 10, 20) for _ in range(65))},
    ],
)
def test_encode_rejects(fields: dict) -> None:
    with pytest.raises(Vn300EncodeError):
        encode_packet(fields)


# ---- hypothesis round trip ---------------------------------------------------------------------------

_INT = {"B": (0, 255), "b": (-128, 127), "H": (0, 2**16 - 1), "h": (-(2**15), 2**15 - 1)}
_INT |= {"I": (0, 2**32 - 1), "Q": (0, 2**64 - 1)}


def _scalar(ch: str) -> st.SearchStrategy:
    if ch == "f":
        return st.floats(width=32, allow_nan=False)
    if ch == "d":
        return st.floats(allow_nan=False)
    return st.integers(*_INT[ch])


def _tuple_of(fmt: str) -> st.SearchStrategy:
    chars, count = [], ""
    for ch in fmt:
        if ch.isdigit():
            count += ch
        else:
            chars += [ch] * int(count or 1)
            count = ""
    return st.tuples(*(_scalar(c) for c in chars))


def _value(key: tuple[str, str]) -> st.SearchStrategy:
    spec = FIELD_BY_KEY[key]
    if spec.var is None:
        return _tuple_of(spec.fmt).map(lambda t: t[0] if len(t) == 1 else t)
    items = st.lists(_tuple_of(spec.var.item_fmt), max_size=4).map(tuple)
    if spec.name == "sat_info":
        return items
    return st.tuples(st.floats(allow_nan=False), st.integers(0, 2**16 - 1), items)


_fields = st.lists(st.sampled_from(sorted(FIELD_BY_KEY)), min_size=1, max_size=8, unique=True).flatmap(
    lambda keys: st.fixed_dictionaries({k: _value(k) for k in keys})
)


@settings(max_examples=300, deadline=None)
@given(fields=_fields, prefix=st.binary(max_size=16).map(lambda b: b.replace(b"\xfa", b"").replace(b"$", b"")))
def test_round_trip(fields: dict, prefix: bytes) -> None:
    raw = encode_packet(fields)
    pkt = decode_packet(raw)
    assert pkt.fields == fields
    assert encode_packet(pkt.fields) == raw
    parser = Vn300Parser()
    out = parser.feed(prefix + raw) + parser.flush()
    assert [(p.offset, p.raw) for p in out] == [(len(prefix), raw)]
    assert parser.stats.skipped_bytes == len(prefix)
