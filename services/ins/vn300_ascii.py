"""VectorNav ASCII messages `$VN<cmd>,<fields>*<cs>\\r\\n` (and NMEA lines of the same shape): parse and build.

Checksum after `*`: 2 hex digits = XOR of all bytes between `$` and `*`; 4 hex digits = CRC-16/XMODEM of the
same bytes (sensor in CRC mode); `XX` = check bypassed (accepted by the sensor, reported as ok here).
Binary output registers 75/76/77: `asyncMode, rateDivisor, groups (hex), one field mask per group (hex)`.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from services.ins.vn300_fields import GROUPS, Vn300Error, crc16_xmodem, group_masks

BINARY_OUTPUT_REGISTERS = (75, 76, 77)
_PRINTABLE = re.compile(r"[\x20-\x7e]*")
_HEX = re.compile(r"[0-9A-Fa-f]+")
_COMMAND = re.compile(r"[A-Za-z0-9]+")


class Vn300AsciiError(Vn300Error):
    """Malformed ASCII message, or a message that cannot be built."""


@dataclass(frozen=True, slots=True)
class AsciiMessage:
    """One text line. `command` is the first comma field without `$` ("VNRRG", "GPRMC")."""

    command: str
    fields: tuple[str, ...]
    checksum_ok: bool
    checksum_kind: str  # "xor8" | "crc16" | "bypass" | "missing" | "invalid"
    offset: int = -1  # byte offset in the stream, -1 when parsed standalone
    length: int = 0  # bytes of the line as given, terminator included

    @property
    def is_vectornav(self) -> bool:
        return self.command.startswith("VN")


def xor8(data: bytes) -> int:
    """The 8-bit ASCII checksum: XOR of all bytes."""
    cs = 0
    for b in data:
        cs ^= b
    return cs


def parse_ascii(line: bytes | str, offset: int = -1) -> AsciiMessage:
    """Parse one line (with or without the trailing CR/LF). Vn300AsciiError if it is not a `$` text line."""
    length = len(line)
    if isinstance(line, bytes | bytearray | memoryview):
        try:
            text = bytes(line).decode("ascii")
        except UnicodeDecodeError as e:
            raise Vn300AsciiError(f"non-ASCII byte in text line at {e.start}") from None
    else:
        text = line
    text = text.rstrip("\r\n")
    if not text.startswith("$"):
        raise Vn300AsciiError("ASCII message must start with '$'")
    if _PRINTABLE.fullmatch(text) is None:
        raise Vn300AsciiError("ASCII message holds a control character")
    body, star, cs_text = text[1:].rpartition("*")
    if not star:
        body, kind, ok = text[1:], "missing", False
    elif cs_text.upper() == "XX":
        kind, ok = "bypass", True
    elif len(cs_text) == 2 and _HEX.fullmatch(cs_text):
        kind, ok = "xor8", int(cs_text, 16) == xor8(body.encode())
    elif len(cs_text) == 4 and _HEX.fullmatch(cs_text):
        kind, ok = "crc16", int(cs_text, 16) == crc16_xmodem(body.encode())
    else:
        kind, ok = "invalid", False
    command, *fields = body.split(",")
    if _COMMAND.fullmatch(command) is None:
        raise Vn300AsciiError(f"ASCII message command {command!r} is not alphanumeric")
    return AsciiMessage(command, tuple(fields), ok, kind, offset, length)


def _field_text(value: str | int | float) -> str:
    text = str(value)
    if any(c in text for c in ",*$\r\n") or _PRINTABLE.fullmatch(text) is None:
        raise Vn300AsciiError(f"field {text!r} cannot be sent in an ASCII message")
    return text


def build_ascii(command: str, fields: Iterable[str | int | float] = (), checksum: str = "xor8") -> bytes:
    """`$<command>,<fields>*<cs>\\r\\n`; checksum "xor8" (2 hex), "crc16" (4 hex) or "bypass" (`*XX`)."""
    if not command:
        raise Vn300AsciiError("empty command")
    body = ",".join([_field_text(command), *(_field_text(f) for f in fields)])
    if checksum == "xor8":
        cs = f"{xor8(body.encode()):02X}"
    elif checksum == "crc16":
        cs = f"{crc16_xmodem(body.encode()):04X}"
    elif checksum == "bypass":
        cs = "XX"
    else:
        raise Vn300AsciiError(f"unknown checksum kind {checksum!r}")
    return f"${body}*{cs}\r\n".encode()


def read_register(register: int, checksum: str = "xor8") -> bytes:
    """`$VNRRG,<reg>` request."""
    return build_ascii("VNRRG", [f"{register:02d}"], checksum)


def write_register(register: int, values: Iterable[str | int | float], checksum: str = "xor8") -> bytes:
    """`$VNWRG,<reg>,<values...>` request."""
    return build_ascii("VNWRG", [f"{register:02d}", *values], checksum)


@dataclass(frozen=True, slots=True)
class BinaryOutputConfig:
    """Content of binary output register 75/76/77."""

    register: int
    async_mode: int  # bit 0: serial port 1, bit 1: serial port 2
    rate_divisor: int  # output rate = IMU rate / rate_divisor
    selection: tuple[tuple[str, tuple[str, ...]], ...]  # (group name, field names), groups ascending


def binary_output_fields(
    register: int, async_mode: int, rate_divisor: int, selection: Sequence[tuple[str, Sequence[str]]]
) -> list[str]:
    """The register values `asyncMode, rateDivisor, groups, masks...` as sent after `$VNWRG,<reg>`."""
    if register not in BINARY_OUTPUT_REGISTERS:
        raise Vn300AsciiError(f"binary output registers are {BINARY_OUTPUT_REGISTERS}, not {register}")
    if not 0 <= async_mode <= 3 or not 1 <= rate_divisor <= 0xFFFF:
        raise Vn300AsciiError(f"async_mode {async_mode} / rate_divisor {rate_divisor} out of range")
    try:
        masks = group_masks((g, f) for g, names in selection for f in names)
    except Vn300Error as e:
        raise Vn300AsciiError(str(e)) from None
    if not masks:
        raise Vn300AsciiError("binary output needs at least one field")
    for g, words in masks:
        # The ASCII form of the extension bytes/words is not confirmed [U]; refuse rather than guess.
        if g.number > 6 or len(words) > 1:
            raise Vn300AsciiError(f"group {g.name} / fields >= 15 need the extension format (unsupported)")
    groups = sum(1 << g.number for g, _ in masks)
    return [str(async_mode), str(rate_divisor), f"{groups:02X}", *(f"{ws[0]:04X}" for _, ws in masks)]


def binary_output_command(
    register: int,
    async_mode: int,
    rate_divisor: int,
    selection: Sequence[tuple[str, Sequence[str]]],
    checksum: str = "xor8",
) -> bytes:
    """`$VNWRG,75,2,8,01,0128*XX`-style command configuring a binary output register."""
    return write_register(register, binary_output_fields(register, async_mode, rate_divisor, selection), checksum)


def parse_binary_output(msg: AsciiMessage) -> BinaryOutputConfig:
    """A `$VNRRG`/`$VNWRG` reply for register 75/76/77 -> its configuration."""
    if msg.command not in ("VNRRG", "VNWRG") or len(msg.fields) < 4:
        raise Vn300AsciiError(f"not a binary output register message: {msg.command} {msg.fields}")
    try:
        register, async_mode, rate_divisor = (int(v) for v in msg.fields[:3])
        groups = int(msg.fields[3], 16)
        masks = [int(v, 16) for v in msg.fields[4:]]
    except ValueError:
        raise Vn300AsciiError(f"bad number in binary output register message {msg.fields}") from None
    if register not in BINARY_OUTPUT_REGISTERS:
        raise Vn300AsciiError(f"register {register} is not a binary output register")
    numbers = [n for n in range(7) if groups >> n & 1]
    if groups >> 7 or len(numbers) != len(masks):
        raise Vn300AsciiError(f"groups 0x{groups:02X} do not match {len(masks)} field masks")
    selection = []
    for n, mask in zip(numbers, masks, strict=True):
        g = GROUPS[n]
        unknown = [b for b in range(16) if mask >> b & 1 and b not in g.fields]
        if unknown:
            raise Vn300AsciiError(f"unknown field bits {unknown} in group {g.name}")
        selection.append((g.name, tuple(g.fields[b].name for b in range(16) if mask >> b & 1)))
    return BinaryOutputConfig(register, async_mode, rate_divisor, tuple(selection))
