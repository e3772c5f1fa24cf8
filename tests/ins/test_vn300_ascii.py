"""ASCII `$VN...*XX` messages: checksums, parsing, building, binary output registers 75/76/77."""

from __future__ import annotations

import pytest

from services.ins.vn300_ascii import (
    Vn300AsciiError,
    binary_output_command,
    binary_output_fields,
    build_ascii,
    parse_ascii,
    parse_binary_output,
    read_register,
    write_register,
    xor8,
)
from services.ins.vn300_fields import crc16_xmodem


@pytest.mark.parametrize(
    ("line", "command", "fields"),
    [
        (b"$VNRRG,11*73\r\n", "VNRRG", ("11",)),
        (b"$VNERR,03*72\r\n", "VNERR", ("03",)),
        (b"$VNRRG,01,VN-200T-CR*31\r\n", "VNRRG", ("01", "VN-200T-CR")),
    ],
)
def test_protocol_vectors(line: bytes, command: str, fields: tuple[str, ...]) -> None:
    msg = parse_ascii(line)
    assert (msg.command, msg.fields, msg.checksum_ok, msg.checksum_kind) == (command, fields, True, "xor8")
    assert msg.length == len(line)
    assert build_ascii(command, fields) == line


def test_xor_checksum_value() -> None:
    assert xor8(b"VNRRG,11") == 0x73


def test_bad_checksum_is_reported_not_raised() -> None:
    msg = parse_ascii("$VNRRG,11*74")
    assert msg.checksum_ok is False and msg.checksum_kind == "xor8"
    assert parse_ascii("$VNRRG,11*7G").checksum_kind == "invalid"
    assert parse_ascii("$VNRRG,11").checksum_kind == "missing"


def test_crc16_mode_and_bypass() -> None:
    line = build_ascii("VNRRG", ["11"], checksum="crc16")
    assert line == f"$VNRRG,11*{crc16_xmodem(b'VNRRG,11'):04X}\r\n".encode()
    msg = parse_ascii(line)
    assert msg.checksum_ok and msg.checksum_kind == "crc16"
    assert build_ascii("VNRRG", ["11"], checksum="bypass") == b"$VNRRG,11*XX\r\n"
    assert parse_ascii(b"$VNRRG,11*XX\r\n").checksum_kind == "bypass"


def test_nmea_line() -> None:
    msg = parse_ascii(b"$GPGGA,000013.800,,,,,0,00,,,M,,M,,*72\r\n")
    assert msg.command == "GPGGA" and msg.checksum_ok and not msg.is_vectornav
    assert msg.fields[0] == "000013.800" and len(msg.fields) == 14


@pytest.mark.parametrize("bad", [b"VNRRG,11*73", b"$\xffVN*00", b"$VN\x01RRG*00", b"$*00", b"$ \n", ""])
def test_malformed_lines_raise(bad: bytes | str) -> None:
    with pytest.raises(Vn300AsciiError):
        parse_ascii(bad)


def test_register_requests() -> None:
    assert read_register(11) == b"$VNRRG,11*73\r\n"
    line = write_register(6, [0])
    assert line.startswith(b"$VNWRG,06,0*") and parse_ascii(line).checksum_ok
    with pytest.raises(Vn300AsciiError):
        write_register(6, ["a,b"])
    with pytest.raises(Vn300AsciiError):
        build_ascii("VNRRG", ["1"], checksum="md5")


def test_binary_output_register_example() -> None:
    """protocols.md: `$VNWRG,75,2,8,01,0128*XX` = serial 2, divisor 8, Common YPR|AngularRate|Accel."""
    selection = [("common", ["yaw_pitch_roll", "angular_rate", "accel"])]
    assert binary_output_fields(75, 2, 8, selection) == ["2", "8", "01", "0128"]
    # With MagPres added the mask is the one of the real packet header `FA 01 28 05` (LE 0x0528).
    with_mag = [("common", ["yaw_pitch_roll", "angular_rate", "accel", "mag_pres"])]
    assert binary_output_fields(75, 2, 8, with_mag)[3] == "0528"
    line = binary_output_command(75, 2, 8, selection)
    assert line == build_ascii("VNWRG", ["75", "2", "8", "01", "0128"])
    assert binary_output_command(75, 2, 8, selection, checksum="bypass") == b"$VNWRG,75,2,8,01,0128*XX\r\n"


def test_binary_output_round_trip() -> None:
    selection = [
        ("common", ("time_startup",)),
        ("imu", ("uncomp_accel", "uncomp_gyro")),
        ("ins", ("ins_status", "pos_lla", "vel_ned")),
    ]
    line = binary_output_command(76, 1, 4, selection)
    assert line.startswith(b"$VNWRG,76,1,4,25,0001,000C,0013*")
    cfg = parse_binary_output(parse_ascii(line))
    assert (cfg.register, cfg.async_mode, cfg.rate_divisor) == (76, 1, 4)
    assert cfg.selection == tuple((g, tuple(f)) for g, f in selection)


@pytest.mark.parametrize(
    ("register", "selection"),
    [
        (74, [("common", ["accel"])]),  # not a binary output register
        (75, []),  # nothing selected
        (75, [("imu", ["no_such_field"])]),
        (75, [("gnss3", ["tow"])]),  # needs the groups extension byte
        (75, [("gnss1", ["raw_meas"])]),  # needs the field extension word
    ],
)
def test_binary_output_rejects(register: int, selection: list) -> None:
    with pytest.raises(Vn300AsciiError):
        binary_output_command(register, 1, 1, selection)


def test_parse_binary_output_rejects_mismatch() -> None:
    with pytest.raises(Vn300AsciiError):
        parse_binary_output(parse_ascii(build_ascii("VNRRG", ["75", "1", "8", "03", "0001"])))  # 2 groups, 1 mask
    with pytest.raises(Vn300AsciiError):
        parse_binary_output(parse_ascii(build_ascii("VNRRG", ["75", "1", "8", "10", "0200"])))  # bit 9 undefined
