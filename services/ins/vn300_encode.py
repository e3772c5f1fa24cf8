"""Build VectorNav binary packets from field values (protocol units, as `Vn300Packet.fields` holds them).

`encode_packet(decode_packet(raw).fields) == raw` for every packet whose reserved bytes are zero.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping
from typing import Any

from services.ins.vn300_fields import (
    MAX_GNSS_ITEMS,
    SAT_INFO,
    SYNC,
    FieldSpec,
    Vn300Error,
    crc16_xmodem,
    layout_header,
)


class Vn300EncodeError(Vn300Error):
    """A value does not fit the field it is meant for."""


def _flat(spec: FieldSpec, value: Any) -> tuple[Any, ...]:
    vals = tuple(value) if isinstance(value, Iterable) and not isinstance(value, str | bytes) else (value,)
    if len(vals) != spec.count:
        raise Vn300EncodeError(f"{spec.group}.{spec.name} needs {spec.count} values, got {len(vals)}")
    return vals


def _pack(st: struct.Struct, vals: Iterable[Any], what: str) -> bytes:
    try:
        return st.pack(*vals)
    except (struct.error, TypeError, OverflowError) as e:
        raise Vn300EncodeError(f"{what}: {e}") from None


def encode_field(spec: FieldSpec, value: Any) -> bytes:
    """One field's payload bytes."""
    what = f"{spec.group}.{spec.name}"
    if spec.st is not None:
        return _pack(spec.st, _flat(spec, value), what)
    var = spec.var
    assert var is not None
    try:
        head, items = ((), value) if var is SAT_INFO else ((value[0], value[1]), value[2])
        items = [tuple(it) for it in items]
    except (TypeError, IndexError, ValueError):
        raise Vn300EncodeError(f"{what}: malformed value {value!r}") from None
    if len(items) > MAX_GNSS_ITEMS:
        raise Vn300EncodeError(f"{what}: {len(items)} items > {MAX_GNSS_ITEMS}")
    out = [_pack(var.header, (*head, len(items), 0), what)]
    out.extend(_pack(var.item, it, what) for it in items)
    return b"".join(out)


def encode_packet(fields: Mapping[tuple[str, str], Any]) -> bytes:
    """{(group, field): value} -> complete packet: sync, groups, masks, payload in bit order, CRC."""
    try:
        header, order = layout_header(fields.keys())
    except Vn300EncodeError:
        raise
    except Vn300Error as e:
        raise Vn300EncodeError(str(e)) from None
    body = header + b"".join(encode_field(spec, fields[spec.key]) for spec in order)
    return bytes([SYNC]) + body + crc16_xmodem(body).to_bytes(2, "big")


_SI_SCALE = {"deg": math.pi / 180.0, "gauss": 1e-4, "kPa": 1e3, "s": 1e9}


def from_si(spec: FieldSpec, value: Any) -> Any:
    """Inverse of the SI view for fixed numeric fields: rad -> deg, T -> gauss, Pa -> kPa, ns -> s.

    Handy for the simulator, which works in SI; integer fields are passed through unchanged.
    """
    if spec.st is None or spec.units == ("utc",):
        raise Vn300EncodeError(f"{spec.group}.{spec.name}: no SI conversion for this field")
    vals = _flat(spec, value)
    units = spec.units * len(vals) if len(spec.units) == 1 else spec.units
    out = tuple(v / _SI_SCALE[u] if u in _SI_SCALE else v for v, u in zip(vals, units, strict=True))
    return out[0] if len(out) == 1 else out


class PacketEncoder:
    """`encode_packet` for one fixed field selection, with the header and field order computed once.

    `encode(values)` takes the values in selection order (protocol units), as a mapping or a sequence.
    """

    def __init__(self, keys: Iterable[tuple[str, str]]) -> None:
        self.keys = tuple(keys)
        try:
            self._header, self._order = layout_header(self.keys)
        except Vn300Error as e:
            raise Vn300EncodeError(str(e)) from None
        index = {k: i for i, k in enumerate(self.keys)}
        self._perm = [index[s.key] for s in self._order]

    def encode(self, values: Mapping[tuple[str, str], Any] | list[Any] | tuple[Any, ...]) -> bytes:
        if isinstance(values, Mapping):
            vals = [values[s.key] for s in self._order]
        else:
            if len(values) != len(self.keys):
                raise Vn300EncodeError(f"expected {len(self.keys)} values, got {len(values)}")
            vals = [values[i] for i in self._perm]
        body = self._header + b"".join(encode_field(s, v) for s, v in zip(self._order, vals, strict=True))
        return bytes([SYNC]) + body + crc16_xmodem(body).to_bytes(2, "big")
