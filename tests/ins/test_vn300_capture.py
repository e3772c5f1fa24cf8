"""The real VN-100 capture F00294 (binary packets + NMEA + logger text) against its reference CSV F00294_B."""

from __future__ import annotations

import json
import math
import re

import pytest

from services.ins.vn300_ascii import AsciiMessage
from services.ins.vn300_binary import Vn300Packet, Vn300Parser, decode_stream, packet_si

# F00294_B columns, in packet order: IMU UncompMag/Accel/Gyro, Temp, Pres; Attitude YPR, DCM, MagNed, AccelNed.
CSV_FIELDS = [
    ("imu", "uncomp_mag", 3),
    ("imu", "uncomp_accel", 3),
    ("imu", "uncomp_gyro", 3),
    ("imu", "temp", 1),
    ("imu", "pres", 1),
    ("attitude", "yaw_pitch_roll", 3),
    ("attitude", "dcm", 9),
    ("attitude", "mag_ned", 3),
    ("attitude", "accel_ned", 3),
]
MISSED_OFFSET = 11754


def _parse_all(data: bytes, chunks: list[int] | None = None) -> tuple[list, Vn300Parser]:
    parser = Vn300Parser()
    out: list = []
    if chunks is None:
        out += parser.feed(data)
    else:
        pos = 0
        for size in chunks:
            out += parser.feed(data[pos : pos + size])
            pos += size
        out += parser.feed(data[pos:])
    out += parser.flush()
    return out, parser


def _flat(pkt: Vn300Packet) -> list[float]:
    vals: list[float] = []
    for group, name, count in CSV_FIELDS:
        v = pkt.fields[(group, name)]
        vals.extend([v] if count == 1 else v)
    return vals


def _matches(printed: list[str], values: list[float]) -> bool:
    """Each printed value (7 significant digits, %e) is the decoded float32 rounded to that precision."""
    for text, v in zip(printed, values, strict=True):
        exponent = int(text.split("e")[1])
        if abs(float(text) - v) > 0.5000001 * 10.0 ** (exponent - 6):
            return False
    return True


def test_capture_counts(f00294: bytes) -> None:
    out, parser = _parse_all(f00294)
    packets = [o for o in out if isinstance(o, Vn300Packet)]
    lines = [o for o in out if isinstance(o, AsciiMessage)]
    st = parser.stats
    assert (st.packets, st.crc_errors, st.unsupported, st.truncated) == (99, 0, 0, 0)
    assert len(packets) == 99 and all(len(p.raw) == 124 for p in packets)
    assert {p.raw[:6] for p in packets} == {bytes.fromhex("fa143e003a00")}
    # Text lines: every '$...\n' line outside the packets is an NMEA sentence with a valid checksum.
    # (One packet's CRC bytes read "$ " and are followed by "\n": that is no text line.)
    masked = bytearray(f00294)
    for p in packets:
        masked[p.offset : p.offset + 124] = bytes(124)
    expected_lines = re.findall(rb"\$[\x20-\x7e\r]*\n", masked)
    assert st.ascii_messages == len(expected_lines) == len(lines) == 21
    assert {m.command for m in lines} == {"GPRMC", "GPGGA"} and all(m.checksum_ok for m in lines)
    # Every byte is accounted for exactly once; the logger's "M,4169" lines are skipped bytes.
    assert st.skipped_bytes == len(f00294) - 99 * 124 - sum(len(x) for x in expected_lines) == 1828
    assert parser.pending == 0


def test_capture_offsets_and_adjacent_packet(f00294: bytes) -> None:
    out, _ = _parse_all(f00294)
    packets = [o for o in out if isinstance(o, Vn300Packet)]
    for p in packets:
        assert f00294[p.offset : p.offset + 124] == p.raw
    idx = [p.offset for p in packets].index(MISSED_OFFSET)
    # The missed packet starts right where the previous one ends: no text in between.
    assert packets[idx - 1].offset + 124 == MISSED_OFFSET


@pytest.mark.parametrize("chunk", [1, 2, 5, 7, 64, 123, 124, 125, 1000])
def test_capture_split_across_feeds(f00294: bytes, chunk: int) -> None:
    whole, p1 = _parse_all(f00294)
    split, p2 = _parse_all(f00294, [chunk] * (len(f00294) // chunk))
    assert p2.stats == p1.stats
    assert [(type(o), o.offset) for o in split] == [(type(o), o.offset) for o in whole]
    assert [o.raw for o in split if isinstance(o, Vn300Packet)] == [o.raw for o in whole if isinstance(o, Vn300Packet)]


def test_capture_matches_reference_csv(f00294: bytes, f00294_csv: tuple[list[str], list[list[str]]]) -> None:
    header, rows = f00294_csv
    assert header[:3] == ["MagX", "MagY", "MagZ"] and header[-3:] == ["AccNED1", "AccNED2", "ACCNED3"]
    assert len(header) == 29 and len(rows) == 98 and all(len(r) == 29 for r in rows)
    packets = [o for o in _parse_all(f00294)[0] if isinstance(o, Vn300Packet)]
    values = [_flat(p) for p in packets]
    # Find the one packet the CSV lacks: the first index where the rows stop matching.
    missing = next(i for i in range(99) if i == 98 or not _matches(rows[i], values[i]))
    assert packets[missing].offset == MISSED_OFFSET
    others = values[:missing] + values[missing + 1 :]
    assert all(_matches(r, v) for r, v in zip(rows, others, strict=True))
    # ... and the missed packet matches no CSV row at all (it is not a duplicate of a neighbour).
    assert not any(_matches(r, values[missing]) for r in rows)


def test_capture_first_packet_si(f00294: bytes) -> None:
    pkt = next(o for o in _parse_all(f00294)[0] if isinstance(o, Vn300Packet))
    si = packet_si(pkt)
    # First CSV row: yaw 135.9274 deg, pres 102.0880 kPa, temp 19.45568 degC, UncompMag X -0.08801926 gauss.
    assert si["attitude.yaw_pitch_roll"][0] == pytest.approx(math.radians(135.9274), abs=1e-6)
    assert si["imu.pres"] == pytest.approx(102088.0, abs=0.1)
    assert si["imu.temp"] == pytest.approx(19.45568, abs=1e-5)
    assert si["imu.uncomp_mag"][0] == pytest.approx(-0.08801926e-4, rel=1e-6)
    assert si["attitude.accel_ned"][2] == pytest.approx(-9.756364, abs=1e-6)


def test_decode_stream_json(f00294: bytes) -> None:
    items = list(decode_stream(f00294))
    assert len(items) == 100
    summary = items[-1]
    assert summary == {
        "summary": True,
        "packets": 99,
        "crc_errors": 0,
        "skipped_bytes": 1828,
        "ascii_messages": 21,
        "unsupported": 0,
        "truncated": 0,
    }
    first = items[0]
    assert first["offset"] == 64 and first["groups"] == "14"
    assert len(first["attitude.dcm"]) == 9
    assert json.loads(json.dumps(items)) == items
