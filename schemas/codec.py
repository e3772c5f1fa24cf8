"""msgpack encoding of messages, with validation on decode.

Wire layout of every message: a msgpack map whose first entry is ``"h": [stamp_ns, seq, frame, version]``,
followed by one entry per field. Arrays are ``[dtype, shape, bytes]`` (raw little-endian). Decoding checks
every field and raises one error type, ``SchemaError``, naming the key expression and the field.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, TypeVar

import msgpack

from schemas.fields import FieldError, Kind

HEADER = "h"
MAX_PAYLOAD = 64 << 20


class SchemaError(ValueError):
    """A payload that is not a valid message for its key expression."""

    def __init__(self, key: str, field: str, reason: str) -> None:
        super().__init__(f"{key}: field {field!r}: {reason}")
        self.key = key
        self.field = field
        self.reason = reason


@dataclasses.dataclass(slots=True)
class Header:
    """stamp: measurement time, int ns on the global (GPS) time base; seq: per publisher and key."""

    stamp: int = 0
    seq: int = 0
    frame: str = ""


@dataclasses.dataclass(slots=True)
class Message:
    """Base of every message type. Subclasses are dataclasses declared with ``schemas.fields.field``."""

    VERSION: ClassVar[int] = 1
    FRAME: ClassVar[str] = ""
    header: Header = dataclasses.field(default_factory=Header)

    @classmethod
    def kinds(cls) -> tuple[tuple[str, Kind], ...]:
        cached = cls.__dict__.get("_kinds")
        if cached is None:
            cached = tuple(
                (f.name, f.metadata["kind"]) for f in dataclasses.fields(cls) if f.name != HEADER_FIELD
            )
            cls._kinds = cached  # type: ignore[attr-defined]
        return cached


HEADER_FIELD = "header"
M = TypeVar("M", bound=Message)

_packer = msgpack.Packer(use_bin_type=True)


def encode(msg: Message, key: str = "") -> bytes:
    """Message -> msgpack bytes. Raises SchemaError for a value that would not decode."""
    h = msg.header
    out: dict[str, Any] = {HEADER: [int(h.stamp), int(h.seq), h.frame or msg.FRAME, msg.VERSION]}
    for name, kind in msg.kinds():
        try:
            out[name] = kind.to_wire(getattr(msg, name))
        except FieldError as e:
            raise SchemaError(key or type(msg).__name__, name, str(e)) from None
    if not isinstance(h.stamp, int) or h.stamp < 0:
        raise SchemaError(key or type(msg).__name__, "header.stamp", f"invalid stamp {h.stamp!r}")
    return _packer.pack(out)


def _unpack(payload: bytes, key: str) -> Any:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise SchemaError(key, "<payload>", "payload is not bytes")
    if len(payload) > MAX_PAYLOAD:
        raise SchemaError(key, "<payload>", f"{len(payload)} bytes exceeds {MAX_PAYLOAD}")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises many types (ValueError, ExtraData, FormatError, ...)
        raise SchemaError(key, "<payload>", f"not msgpack: {type(e).__name__}: {e}") from None


def _header(obj: Any, key: str) -> tuple[int, int, str, int]:
    if not isinstance(obj, dict):
        raise SchemaError(key, "<payload>", f"expected a map, got {type(obj).__name__}")
    h = obj.get(HEADER)
    if not isinstance(h, list) or len(h) != 4:
        raise SchemaError(key, "header", "missing or malformed header")
    stamp, seq, frame, version = h
    for name, v in (("stamp", stamp), ("seq", seq), ("version", version)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise SchemaError(key, f"header.{name}", f"expected a non-negative integer, got {v!r}")
    if not isinstance(frame, str):
        raise SchemaError(key, "header.frame", "expected a string")
    return stamp, seq, frame, version


def decode_as(cls: type[M], payload: bytes, key: str = "") -> M:
    """msgpack bytes -> a validated message of type ``cls``."""
    key = key or cls.__name__
    obj = _unpack(payload, key)
    stamp, seq, frame, version = _header(obj, key)
    if version != cls.VERSION:
        raise SchemaError(key, "header.version", f"unknown version {version} of {cls.__name__}")
    values: dict[str, Any] = {}
    for name, kind in cls.kinds():
        if name not in obj:
            raise SchemaError(key, name, "missing")
        try:
            values[name] = kind.from_wire(obj[name])
        except FieldError as e:
            raise SchemaError(key, name, str(e)) from None
    if len(obj) != len(values) + 1:
        extra = sorted(set(obj) - set(values) - {HEADER})
        raise SchemaError(key, extra[0] if extra else "<payload>", "unexpected field")
    return cls(header=Header(stamp, seq, frame), **values)


def peek_header(payload: bytes, key: str = "") -> Header:
    """Read only the header (cheap for large payloads: the header is the first map entry)."""
    try:
        up = msgpack.Unpacker(raw=False, strict_map_key=True, max_buffer_size=MAX_PAYLOAD)
        up.feed(payload)
        n = up.read_map_header()
        if n < 1 or up.unpack() != HEADER:
            raise SchemaError(key, "header", "header is not the first entry")
        h = up.unpack()
    except SchemaError:
        raise
    except Exception as e:
        raise SchemaError(key, "<payload>", f"not msgpack: {type(e).__name__}") from None
    stamp, seq, frame, _ = _header({HEADER: h}, key)
    return Header(stamp, seq, frame)


def to_plain(msg: Message) -> dict[str, Any]:
    """A JSON-friendly view of a message (arrays as nested lists), for `fsd echo` and decode tools."""
    out: dict[str, Any] = {"stamp": msg.header.stamp, "seq": msg.header.seq, "frame": msg.header.frame}
    for name, _ in msg.kinds():
        v = getattr(msg, name)
        if hasattr(v, "tolist"):
            v = v.tolist()
        elif isinstance(v, bytes):
            v = v.hex()
        elif hasattr(v, "name") and isinstance(v, int):
            v = v.name
        out[name] = v
    return out
