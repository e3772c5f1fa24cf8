"""Streaming parser for VectorNav binary packets mixed with ASCII/NMEA text lines. Pure: bytes in, objects out.

Frame: 0xFA | groups byte(s) | mask word(s) per group | payload | CRC-16/XMODEM big-endian, where the CRC over
everything after the sync byte, CRC included, is 0. Field table: `vn300_fields`.

Resynchronisation: a candidate starts at 0xFA or '$'. A binary candidate that cannot be sized (unknown group or
field bit, absurd satellite count) or fails its CRC is dropped by ONE byte and the search goes on, so a real
packet that starts inside a rejected candidate is still found. A valid packet is consumed whole. A text line is
'$' + printable ASCII + '\\n' (at most `max_line` bytes); anything else starting with '$' is dropped one byte.
Every byte of the stream ends up in exactly one of: a packet, a text line, or `stats.skipped_bytes`.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from datetime import date
from typing import Any

from services.ins.vn300_ascii import AsciiMessage, Vn300AsciiError, parse_ascii
from services.ins.vn300_fields import (
    FIELD_BY_KEY,
    FIELD_EXT_BIT,
    GROUP_EXT_BIT,
    GROUPS,
    MAX_FIELD_WORDS,
    MAX_GNSS_ITEMS,
    MAX_GROUP_BYTES,
    RAW_MEAS,
    SAT_INFO,
    SYNC,
    FieldSpec,
    Vn300Error,
    crc16_xmodem,
)

_CANDIDATE = re.compile(rb"[\xfa$]")
_NEED_MORE = -1
_UNSUPPORTED = -2
_LAYOUT_CACHE_MAX = 512


class Vn300FrameError(Vn300Error):
    """A byte string handed to `decode_packet` is not one valid packet."""


class Vn300CrcError(Vn300FrameError):
    pass


class Vn300TruncatedError(Vn300FrameError):
    pass


class Vn300UnsupportedError(Vn300FrameError):
    """Unknown group/field bit (or an impossible length): the packet cannot be sized."""


@dataclass(frozen=True, slots=True)
class Vn300Packet:
    """One valid binary packet. `fields` maps (group, field) to protocol-unit values (tuples for vectors)."""

    offset: int
    raw: bytes
    fields: dict[tuple[str, str], Any]

    @property
    def groups_hex(self) -> str:
        """The groups byte(s) as hex, e.g. "14" for IMU + Attitude."""
        end = 1
        while self.raw[end] & GROUP_EXT_BIT:
            end += 1
        return self.raw[1 : end + 1].hex()


@dataclass(slots=True)
class Vn300Stats:
    packets: int = 0
    crc_errors: int = 0
    skipped_bytes: int = 0
    ascii_messages: int = 0
    unsupported: int = 0
    truncated: int = 0  # candidates still incomplete at flush() (end of stream)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class _Layout:
    specs: tuple[FieldSpec, ...]
    counts: tuple[int, ...]
    fixed_len: int | None  # payload bytes when no variable field
    fixed_fmt: Any  # struct.Struct of the whole fixed payload


def _make_layout(key: bytes, n_group_bytes: int) -> _Layout | None:
    """Header bytes (after sync) -> layout, None when a group or field number is unknown."""
    pos = n_group_bytes
    specs: list[FieldSpec] = []
    for gi in range(n_group_bytes):
        for bit in range(7):
            if not key[gi] >> bit & 1:
                continue
            group = GROUPS.get(gi * 8 + bit)
            if group is None:
                return None
            wi, n_before = 0, len(specs)
            while True:
                word = key[pos] | key[pos + 1] << 8
                pos += 2
                for b in range(15):
                    if word >> b & 1:
                        spec = group.fields.get(wi * 16 + b)
                        if spec is None:
                            return None
                        specs.append(spec)
                if not word & FIELD_EXT_BIT:
                    break
                wi += 1
            if len(specs) == n_before:
                return None  # a group with an empty mask is not a real packet
    if not specs:
        return None
    if any(s.var is not None for s in specs):
        return _Layout(tuple(specs), (), None, None)
    return _Layout(
        tuple(specs),
        tuple(s.count for s in specs),
        sum(s.size or 0 for s in specs),
        struct.Struct("<" + "".join(s.fmt for s in specs)),
    )


class _Framer:
    """Sizing of a candidate packet; caches layouts by header bytes."""

    def __init__(self) -> None:
        self._cache: dict[bytes, _Layout | None] = {}

    def measure(self, buf: bytes | bytearray, s: int, n: int) -> tuple[int, int, _Layout | None]:
        """-> (total length | _NEED_MORE | _UNSUPPORTED, header length after sync, layout)."""
        i = s + 1
        n_groups = 0
        n_bytes = 0
        while True:
            if i >= n:
                return _NEED_MORE, 0, None
            g = buf[i]
            i += 1
            n_bytes += 1
            n_groups += (g & 0x7F).bit_count()
            if not g & GROUP_EXT_BIT:
                break
            if n_bytes >= MAX_GROUP_BYTES:
                return _UNSUPPORTED, 0, None
        if n_groups == 0:
            return _UNSUPPORTED, 0, None
        for _ in range(n_groups):
            for w in range(MAX_FIELD_WORDS + 1):
                if w == MAX_FIELD_WORDS:
                    return _UNSUPPORTED, 0, None
                if i + 2 > n:
                    return _NEED_MORE, 0, None
                i += 2
                if not buf[i - 1] & (FIELD_EXT_BIT >> 8):  # high byte of the little-endian word
                    break
        key = bytes(buf[s + 1 : i])
        try:
            layout = self._cache[key]
        except KeyError:
            if len(self._cache) >= _LAYOUT_CACHE_MAX:
                self._cache.clear()
            layout = self._cache[key] = _make_layout(key, n_bytes)
        if layout is None:
            return _UNSUPPORTED, 0, None
        header_len = i - s - 1
        if layout.fixed_len is not None:
            return 1 + header_len + layout.fixed_len + 2, header_len, layout
        pos = i
        for spec in layout.specs:
            if spec.var is None:
                pos += spec.size or 0
                continue
            at = pos + spec.var.count_offset
            if at >= n:
                return _NEED_MORE, 0, None
            count = buf[at]
            if count > MAX_GNSS_ITEMS:
                return _UNSUPPORTED, 0, None
            pos += spec.var.header.size + count * spec.var.item.size
        return pos + 2 - s, header_len, layout


def _decode(buf: bytes, s: int, header_len: int, layout: _Layout) -> dict[tuple[str, str], Any]:
    pos = s + 1 + header_len
    fields: dict[tuple[str, str], Any] = {}
    if layout.fixed_fmt is not None:
        vals = layout.fixed_fmt.unpack_from(buf, pos)
        k = 0
        for spec, c in zip(layout.specs, layout.counts, strict=True):
            fields[spec.key] = vals[k] if c == 1 else vals[k : k + c]
            k += c
        return fields
    for spec in layout.specs:
        var = spec.var
        if var is None:
            assert spec.st is not None
            vals = spec.st.unpack_from(buf, pos)
            fields[spec.key] = vals[0] if len(vals) == 1 else vals
            pos += spec.st.size
            continue
        head = var.header.unpack_from(buf, pos)
        count = buf[pos + var.count_offset]
        pos += var.header.size
        items = tuple(var.item.unpack_from(buf, pos + k * var.item.size) for k in range(count))
        pos += count * var.item.size
        fields[spec.key] = items if var is SAT_INFO else (head[0], head[1], items)
    return fields


class Vn300Parser:
    """Incremental parser: `feed(bytes)` returns the packets and text lines completed so far, in stream order.

    Call `flush()` at the end of a stream to resolve candidates still waiting for bytes.
    """

    def __init__(self, max_line: int = 512) -> None:
        self.stats = Vn300Stats()
        self.max_line = max_line
        self._line = re.compile(rb"\$[\x20-\x7e\r]{0,%d}" % (max_line - 2))
        self._buf = bytearray()
        self._base = 0  # stream offset of self._buf[0]
        self._framer = _Framer()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Vn300Packet | AsciiMessage]:
        self._buf += data
        return self._drain(final=False)

    def flush(self) -> list[Vn300Packet | AsciiMessage]:
        return self._drain(final=True)

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a candidate."""
        return len(self._buf)

    def _drain(self, final: bool) -> list[Vn300Packet | AsciiMessage]:
        buf, st, out = self._buf, self.stats, []
        n, pos = len(buf), 0
        while pos < n:
            m = _CANDIDATE.search(buf, pos)
            if m is None:
                st.skipped_bytes += n - pos
                pos = n
                break
            s = m.start()
            st.skipped_bytes += s - pos
            pos = s
            if buf[s] == SYNC:
                length, header_len, layout = self._framer.measure(buf, s, n)
                if length == _UNSUPPORTED:
                    st.unsupported += 1
                elif length == _NEED_MORE or s + length > n:
                    if not final:
                        break
                    st.truncated += 1
                elif crc16_xmodem(memoryview(buf)[s + 1 : s + length]) != 0:
                    st.crc_errors += 1
                else:
                    assert layout is not None
                    raw = bytes(buf[s : s + length])
                    out.append(Vn300Packet(self._base + s, raw, _decode(raw, 0, header_len, layout)))
                    st.packets += 1
                    pos = s + length
                    continue
            else:
                lm = self._line.match(buf, s)
                assert lm is not None
                e = lm.end()
                if e < n and buf[e] == 0x0A:
                    try:
                        out.append(parse_ascii(bytes(buf[s : e + 1]), self._base + s))
                    except Vn300AsciiError:
                        st.skipped_bytes += e + 1 - s
                    else:
                        st.ascii_messages += 1
                    pos = e + 1
                    continue
                if e == n and not final:
                    break  # the line may still end in the next feed()
            st.skipped_bytes += 1  # reject this candidate by one byte and search again
            pos = s + 1
        del buf[:pos]
        self._base += pos
        return out


def decode_packet(raw: bytes, offset: int = 0) -> Vn300Packet:
    """Strictly decode exactly one packet; raises a Vn300FrameError subclass on anything else."""
    if not raw or raw[0] != SYNC:
        raise Vn300FrameError("packet must start with the 0xFA sync byte")
    length, header_len, layout = _Framer().measure(raw, 0, len(raw))
    if length == _UNSUPPORTED:
        raise Vn300UnsupportedError("unknown group/field bit or impossible length in header")
    if length == _NEED_MORE or length > len(raw):
        raise Vn300TruncatedError(f"packet truncated: {len(raw)} bytes")
    if length < len(raw):
        raise Vn300FrameError(f"{len(raw) - length} bytes after the end of the packet")
    if crc16_xmodem(raw[1:]) != 0:
        raise Vn300CrcError(f"CRC mismatch (residual 0x{crc16_xmodem(raw[1:]):04X})")
    assert layout is not None
    return Vn300Packet(offset, bytes(raw), _decode(raw, 0, header_len, layout))


# ---- SI view ---------------------------------------------------------------------------------------------

_SCALE = {"deg": math.pi / 180.0, "gauss": 1e-4, "kPa": 1e3}
_EPOCH_ORDINAL = date(1970, 1, 1).toordinal()


def _seconds_to_ns(v: float) -> int | None:
    return round(v * 1e9) if math.isfinite(v) else None


def _si(v: Any, unit: str) -> Any:
    if unit in _SCALE:
        return v * _SCALE[unit]
    if unit == "s":
        return _seconds_to_ns(v)
    return v


def utc_to_unix_ns(utc: tuple[int, ...]) -> int | None:
    """VectorNav TimeUTC (year-2000, month, day, hour, minute, second, ms) -> Unix ns; None if invalid."""
    year, month, day, hour, minute, second, ms = utc
    if not (0 <= hour < 24 and 0 <= minute < 60 and 0 <= second <= 60 and 0 <= ms < 1000):
        return None
    try:
        days = date(2000 + year, month, day).toordinal() - _EPOCH_ORDINAL
    except ValueError:
        return None
    return ((days * 86400 + hour * 3600 + minute * 60 + second) * 1000 + ms) * 1_000_000


def _sat_info_si(items: tuple[tuple[int, ...], ...]) -> list[dict[str, Any]]:
    d = _SCALE["deg"]
    return [
        {"sys": a, "sv_id": b, "flags": c, "cno": e, "qi": q, "el": el * d, "az": az * d}
        for a, b, c, e, q, el, az in items
    ]


def _raw_meas_si(value: tuple[Any, ...]) -> dict[str, Any]:
    tow, week, items = value
    keys = ("sys", "sv_id", "band", "chan", "freq_num", "cno", "flags", "pseudorange", "carrier_phase", "doppler")
    return {"tow": _seconds_to_ns(tow), "week": week, "meas": [dict(zip(keys, it, strict=True)) for it in items]}


def field_si(spec: FieldSpec, value: Any) -> list[tuple[str, Any]]:
    """One decoded field -> [(SI key, SI value)]: angles rad, mag T, pressure Pa, times int ns."""
    base = spec.group
    if spec.var is RAW_MEAS:
        return [(f"{base}.{spec.name}", _raw_meas_si(value))]
    if spec.var is SAT_INFO:
        return [(f"{base}.{spec.name}", _sat_info_si(value))]
    if spec.units == ("utc",):
        return [(f"{base}.{spec.name}", utc_to_unix_ns(value))]
    vals = (value,) if spec.count == 1 else value
    units = spec.units * len(vals) if len(spec.units) == 1 else spec.units
    si = [_si(v, u) for v, u in zip(vals, units, strict=True)]
    parts = spec.parts or ((spec.name, len(si)),)
    out, k = [], 0
    for name, c in parts:
        out.append((f"{base}.{name}", si[k] if c == 1 else si[k : k + c]))
        k += c
    return out


def packet_si(pkt: Vn300Packet) -> dict[str, Any]:
    """All fields of a packet by SI name ("imu.uncomp_accel" in m/s^2, "attitude.yaw_pitch_roll" in rad, ...)."""
    out: dict[str, Any] = {}
    for key, value in pkt.fields.items():
        out.update(field_si(FIELD_BY_KEY[key], value))
    return out


def decode_stream(data: bytes) -> Iterator[dict[str, Any]]:
    """A whole capture -> one JSON-able dict per packet, then a summary dict (backs `fsd decode vn300`)."""
    parser = Vn300Parser()
    for item in [*parser.feed(data), *parser.flush()]:
        if isinstance(item, Vn300Packet):
            yield {"offset": item.offset, "groups": item.groups_hex, **packet_si(item)}
    yield {"summary": True, **parser.stats.as_dict()}
