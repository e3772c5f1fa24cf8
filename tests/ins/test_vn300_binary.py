"""Binary framing: protocol test vectors, CRC, and every bad-input case with exact counter values."""

from __future__ import annotations

import math

import pytest

from services.ins.vn300_ascii import AsciiMessage
from services.ins.vn300_binary import (
    Vn300CrcError,
    Vn300FrameError,
    Vn300Packet,
    Vn300Parser,
    Vn300TruncatedError,
    Vn300UnsupportedError,
    decode_packet,
    packet_si,
    utc_to_unix_ns,
)
from services.ins.vn300_encode import encode_packet
from services.ins.vn300_fields import crc16_xmodem

# Real VN-100 packet (Common: YPR | AngularRate | Accel | MagPres), from a public VN-100 parser unit test;
# protocols.md section 1 lists its decoded values and CRC C0 E9.
REAL = bytes.fromhex(
    "fa012805"
    "a802c33fe789b0423da96ac1d083543a923e0bbb1c2530ba047d1c41"
    "3bb2833d4eea9cbef1bd93bea4558cbd26c7773ef428e64157cec142"
    "c0e9"
)
SYNTHETIC_1S = bytes.fromhex("fa01010000ca9a3b000000009ae0")  # TimeStartup = 1 s


def _parse(*chunks: bytes) -> tuple[list, Vn300Parser]:
    parser = Vn300Parser()
    out: list = []
    for c in chunks:
        out += parser.feed(c)
    out += parser.flush()
    return out, parser


def _counters(parser: Vn300Parser) -> tuple[int, ...]:
    s = parser.stats
    return (s.packets, s.crc_errors, s.skipped_bytes, s.ascii_messages, s.unsupported, s.truncated)


def _packet(yaw: float = 10.0) -> bytes:
    """A packet with no 0xFA or '$' byte after its sync (so counters are exact); checked by the caller."""
    raw = encode_packet({("attitude", "yaw_pitch_roll"): (yaw, 1.0, 2.0), ("imu", "temp"): 21.5})
    assert 0xFA not in raw[1:] and ord("$") not in raw, raw.hex()
    return raw


def test_crc_check_value() -> None:
    assert crc16_xmodem(b"123456789") == 0x31C3


def test_real_vector() -> None:
    assert crc16_xmodem(REAL[1:]) == 0
    pkt = decode_packet(REAL)
    f = pkt.fields
    assert list(f) == [("common", k) for k in ("yaw_pitch_roll", "angular_rate", "accel", "mag_pres")]
    yaw, pitch, roll = f[("common", "yaw_pitch_roll")]
    assert (yaw, pitch, roll) == pytest.approx((1.52, 88.27, -14.67), abs=0.005)
    assert f[("common", "accel")][2] == pytest.approx(-0.306, abs=0.0005)
    mag_pres = f[("common", "mag_pres")]
    assert mag_pres[3] == pytest.approx(28.77, abs=0.005) and mag_pres[4] == pytest.approx(96.90, abs=0.005)
    si = packet_si(pkt)
    assert si["common.yaw_pitch_roll"][1] == pytest.approx(math.radians(pitch), rel=1e-12)
    assert si["common.temp"] == mag_pres[3]
    assert si["common.pres"] == pytest.approx(mag_pres[4] * 1000.0, rel=1e-12)
    assert si["common.mag"] == pytest.approx([m * 1e-4 for m in mag_pres[:3]], rel=1e-12)
    assert encode_packet(f) == REAL


def test_synthetic_time_startup_vector() -> None:
    pkt = decode_packet(SYNTHETIC_1S)
    assert pkt.fields == {("common", "time_startup"): 1_000_000_000}
    assert packet_si(pkt) == {"common.time_startup": 1_000_000_000}
    assert encode_packet({("common", "time_startup"): 1_000_000_000}) == SYNTHETIC_1S


def test_decode_packet_errors() -> None:
    bad_crc = REAL[:-1] + bytes([REAL[-1] ^ 1])
    with pytest.raises(Vn300CrcError):
        decode_packet(bad_crc)
    with pytest.raises(Vn300TruncatedError):
        decode_packet(REAL[:-3])
    with pytest.raises(Vn300UnsupportedError):
        decode_packet(bytes.fromhex("fa100002") + bytes(14))  # attitude field bit 9 is undefined
    with pytest.raises(Vn300FrameError):
        decode_packet(REAL + b"\x00")
    with pytest.raises(Vn300FrameError):
        decode_packet(b"")


def test_clean_stream_of_packets() -> None:
    a, b = _packet(1.0), _packet(2.0)
    out, parser = _parse(a + b)
    assert _counters(parser) == (2, 0, 0, 0, 0, 0)
    assert [p.offset for p in out] == [0, len(a)]
    assert out[1].fields[("attitude", "yaw_pitch_roll")] == (2.0, 1.0, 2.0)


def test_bad_crc_then_good_packet() -> None:
    bad, good = bytearray(_packet(1.0)), _packet(2.0)
    bad[-1] ^= 0x01
    out, parser = _parse(bytes(bad) + good)
    assert _counters(parser) == (1, 1, len(bad), 0, 0, 0)
    assert [p.offset for p in out] == [len(bad)]


def test_truncated_packet_followed_by_packet() -> None:
    """The cut packet's claimed frame swallows the start of the next one: CRC fails, resync finds it."""
    cut, good = _packet(1.0)[:9], _packet(2.0)
    out, parser = _parse(cut + good)
    assert _counters(parser) == (1, 1, 9, 0, 0, 0)
    assert out[0].offset == 9 and out[0].raw == good


def test_truncated_packet_at_end_of_stream() -> None:
    good, cut = _packet(1.0), _packet(2.0)[:20]
    parser = Vn300Parser()
    assert len(parser.feed(good + cut)) == 1
    assert parser.pending == 20  # held back: the rest may still come
    assert parser.flush() == []
    assert _counters(parser) == (1, 0, 20, 0, 0, 1)


def test_garbage_around_packets() -> None:
    garbage = bytes(range(0x25, 0xF0)) + b"\x00\x01\x02"  # no 0xFA, no '$'
    pkt = _packet()
    out, parser = _parse(garbage + pkt + garbage + pkt + garbage)
    assert _counters(parser) == (2, 0, 3 * len(garbage), 0, 0, 0)
    assert [p.offset for p in out] == [len(garbage), 2 * len(garbage) + len(pkt)]


def test_stray_sync_byte_before_packet() -> None:
    """0xFA 0xFA...: the first sync reads the second as a groups byte (group 8 is undefined)."""
    pkt = _packet()
    out, parser = _parse(b"\xfa" + pkt)
    assert _counters(parser) == (1, 0, 1, 0, 1, 0)
    assert out[0].offset == 1


def test_unknown_field_bit() -> None:
    body = bytes.fromhex("100002") + bytes(12)  # attitude, field bit 9 (undefined), 12 payload bytes
    bad = b"\xfa" + body + crc16_xmodem(body).to_bytes(2, "big")
    assert 0xFA not in bad[1:] and ord("$") not in bad
    out, parser = _parse(bad + _packet())
    assert _counters(parser) == (1, 0, len(bad), 0, 1, 0)
    assert out[0].offset == len(bad)


def test_unknown_group_and_too_many_extensions() -> None:
    pkt = _packet()
    unknown_group = bytes.fromhex("fa8001010000")  # second groups byte: group 8 (undefined)
    endless_groups = bytes.fromhex("fa808080")  # a third groups byte is not allowed
    endless_words = bytes.fromhex("fa01008000800080")  # a third mask word is not allowed
    for bad in (unknown_group, endless_groups, endless_words):
        out, parser = _parse(bad + pkt)
        assert _counters(parser) == (1, 0, len(bad), 0, 1, 0), bad.hex()
        assert out[0].raw == pkt


def test_ascii_between_packets() -> None:
    pkt = _packet()
    line = b"$VNRRG,01,VN-200T-CR*31\r\n"
    logger_text = b"M,4169\r\n\r\nB,\n"  # text that is not a '$' line is skipped
    out, parser = _parse(pkt + line + pkt + logger_text + pkt)
    assert _counters(parser) == (3, 0, len(logger_text), 1, 0, 0)
    assert [type(o) for o in out] == [Vn300Packet, AsciiMessage, Vn300Packet, Vn300Packet]
    msg = out[1]
    assert (msg.command, msg.fields, msg.checksum_ok, msg.offset) == (
        "VNRRG",
        ("01", "VN-200T-CR"),
        True,
        len(pkt),
    )


def test_ascii_line_interrupted_by_binary() -> None:
    """A '$' followed by a non-printable byte is no line: one byte dropped, the packet after is found."""
    pkt = _packet()
    out, parser = _parse(b"$VNYMR,1,2" + pkt)
    assert _counters(parser) == (1, 0, 10, 0, 0, 0)
    assert out[0].offset == 10


def test_overlong_ascii_line_is_dropped() -> None:
    parser = Vn300Parser(max_line=32)
    line = b"$VN" + b"A" * 40 + b"\r\n"
    out = parser.feed(line + _packet()) + parser.flush()
    assert len(out) == 1 and isinstance(out[0], Vn300Packet)
    assert parser.stats.skipped_bytes == len(line) and parser.stats.ascii_messages == 0


def test_split_at_every_position() -> None:
    """Two packets and a text line cut into two feeds at every possible point give the same result."""
    stream = _packet(1.0) + b"$VNERR,03*72\r\n" + _packet(2.0)
    whole, ref = _parse(stream)
    for cut in range(1, len(stream)):
        split, parser = _parse(stream[:cut], stream[cut:])
        assert _counters(parser) == _counters(ref) == (2, 0, 0, 1, 0, 0)
        assert [o.offset for o in split] == [o.offset for o in whole]


def test_byte_by_byte_feed() -> None:
    stream = b"xx" + _packet(1.0) + b"$VNERR,03*72\r\n" + _packet(2.0)
    parser = Vn300Parser()
    out = [o for b in stream for o in parser.feed(bytes([b]))] + parser.flush()
    assert [o.offset for o in out] == [2, 2 + len(_packet(1.0)), 16 + len(_packet(1.0))]
    assert _counters(parser) == (2, 0, 2, 1, 0, 0)


def test_utc_to_unix_ns() -> None:
    assert utc_to_unix_ns((26, 6, 1, 12, 0, 0, 250)) == 1_780_315_200_250_000_000
    assert utc_to_unix_ns((0, 0, 0, 0, 0, 0, 0)) is None  # month 0: no time yet
    pkt = decode_packet(encode_packet({("time", "time_utc"): (26, 6, 1, 12, 0, 0, 250)}))
    assert packet_si(pkt) == {"time.time_utc": 1_780_315_200_250_000_000}


def test_text_line_that_is_no_message_is_skipped() -> None:
    """'$ \\n' (F00294 has these bytes as a CRC + newline) is no message: its 3 bytes are skipped."""
    pkt = _packet()
    out, parser = _parse(pkt + b"$ \n" + pkt)
    assert _counters(parser) == (2, 0, 3, 0, 0, 0)
    assert [o.offset for o in out] == [0, len(pkt) + 3]
