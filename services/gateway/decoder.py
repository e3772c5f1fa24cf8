"""CAN frame decoding core of the gateway: raw frames in, typed SI fields of the mapped streams out.

Pure: no I/O, no clock. Every frame either yields a `Decoded` or is counted in `CanDecoder.counters` under
the reason it was dropped; `decode` never raises on frame input.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

from cantools.database import Database, Message

from services.gateway.dbc_map import Protection, StreamMap, compile_mapping, message_protection

# Reasons a frame is rejected (counter keys).
WRONG_DLC = "wrong_dlc"
UNDECODABLE = "undecodable"
OUT_OF_RANGE = "out_of_range"
CHECKSUM = "checksum"
COUNTER_REPEAT = "counter_repeat"


def crc8_j1850(data: bytes, crc: int = 0xFF) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, xorout 0xFF, not reflected (check("123456789") == 0x4B)."""
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def frame_crc(arbitration_id: int, is_extended: bool, data: bytes, crc_byte: int) -> int:
    """The project's E2E checksum: CRC-8/SAE-J1850 over the id (LE) and every payload byte but the CRC."""
    ident = arbitration_id.to_bytes(4 if is_extended else 2, "little")
    return crc8_j1850(ident + data[:crc_byte] + data[crc_byte + 1 :])


class FrameRejected(Exception):
    """A frame of a known message that cannot be used; `reason` is one of the counter keys above."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class FrameSpec:
    """A DBC message with its protection signals, ready for frame checks."""

    message: Message
    protection: Protection

    def decode(self, data: bytes) -> dict[str, Any]:
        """Physical signal values of a frame; raises `FrameRejected` on wrong DLC, CRC, bad bits or range."""
        msg = self.message
        if len(data) != msg.length:
            raise FrameRejected(WRONG_DLC, f"{msg.name}: {len(data)} bytes, DBC says {msg.length}")
        prot = self.protection
        if prot.checksum is not None:
            want = frame_crc(msg.frame_id, msg.is_extended_frame, data, prot.checksum_byte)
            if data[prot.checksum_byte] != want:
                raise FrameRejected(CHECKSUM, f"{msg.name}: crc {data[prot.checksum_byte]:#04x} != {want:#04x}")
        try:
            values = msg.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:  # cantools raises several types on malformed payloads
            raise FrameRejected(UNDECODABLE, f"{msg.name}: {exc}") from None
        for sig in msg.signals:
            v = values.get(sig.name)
            if v is None:
                continue
            tol = abs(sig.scale) / 2
            if (
                (isinstance(v, float) and not math.isfinite(v))
                or (sig.minimum is not None and v < sig.minimum - tol)
                or (sig.maximum is not None and v > sig.maximum + tol)
            ):
                raise FrameRejected(OUT_OF_RANGE, f"{msg.name}.{sig.name}={v} outside [{sig.minimum}, {sig.maximum}]")
        return values


class CounterTracker:
    """Rolling-counter gap detection per (bus, frame id)."""

    def __init__(self) -> None:
        self._last: dict[tuple[str, int], int] = {}

    def observe(self, key: tuple[str, int], value: int, modulus: int) -> int:
        """Number of frames lost before this one (0 if in sequence or first); -1 for a repeated counter."""
        last = self._last.get(key)
        self._last[key] = value
        if last is None:
            return 0
        step = (value - last) % modulus
        return -1 if step == 0 else step - 1


def index_dbc(db: Database) -> dict[tuple[int, bool], FrameSpec]:
    """(frame id, is_extended) -> FrameSpec for every message of a DBC (protection by naming convention)."""
    return {(m.frame_id, bool(m.is_extended_frame)): FrameSpec(m, message_protection(m)) for m in db.messages}


class Decoded(NamedTuple):
    """One decoded sample: `stream` and its typed `fields` (SI, ints for times/counts), plus provenance."""

    stream: str
    fields: dict[str, Any]
    rx_time_ns: int
    bus: str
    message: str
    counter: int | None


class CanDecoder:
    """Decodes frames of several buses into the mapped streams.

    `counters` (a `collections.Counter`) holds: frames, decoded, unknown_bus, unknown_id, unmapped, malformed,
    wrong_dlc, undecodable, out_of_range, checksum, counter_repeat, counter_gap (events), frames_lost
    (frames missing according to the counters), and rx.<stream> per decoded stream.
    """

    def __init__(self, dbcs_by_bus: Mapping[str, Database], mapping: Mapping[str, Any]) -> None:
        self.streams = compile_mapping(mapping, dbcs_by_bus)
        self._index = {bus: index_dbc(db) for bus, db in dbcs_by_bus.items()}
        by_frame: dict[tuple[str, int], StreamMap] = {}
        for sm in self.streams.values():
            by_frame[(sm.bus, sm.message.frame_id)] = sm
            # the stream's protection (possibly named explicitly in the mapping) wins over the convention
            self._index[sm.bus][(sm.message.frame_id, bool(sm.message.is_extended_frame))] = FrameSpec(
                sm.message, sm.protection
            )
        self._by_frame = by_frame
        self._tracker = CounterTracker()
        self.counters: Counter[str] = Counter()

    def decode(
        self, bus: str, arbitration_id: int, data: bytes, rx_time_ns: int, is_extended: bool | None = None
    ) -> Decoded | None:
        """Decode one frame; None (and a counted reason) when it is unknown, unmapped or rejected."""
        c = self.counters
        c["frames"] += 1
        try:
            payload = bytes(data)
            ident = int(arbitration_id)
            rx = int(rx_time_ns)
        except (TypeError, ValueError, OverflowError):
            c["malformed"] += 1
            return None
        index = self._index.get(bus) if isinstance(bus, str) else None
        if index is None:
            c["unknown_bus"] += 1
            return None
        ext = ident > 0x7FF if is_extended is None else bool(is_extended)
        spec = index.get((ident, ext))
        if spec is None:
            c["unknown_id"] += 1
            return None
        try:
            values = spec.decode(payload)
        except FrameRejected as rej:
            c[rej.reason] += 1
            return None
        counter = None
        prot = spec.protection
        if prot.counter is not None:
            counter = int(values[prot.counter.name])
            lost = self._tracker.observe((bus, ident), counter, prot.counter_modulus)
            if lost < 0:
                c[COUNTER_REPEAT] += 1
                return None
            if lost:
                c["counter_gap"] += 1
                c["frames_lost"] += lost
        sm = self._by_frame.get((bus, ident))
        if sm is None:
            c["unmapped"] += 1
            return None
        c["decoded"] += 1
        c[f"rx.{sm.stream}"] += 1
        return Decoded(sm.stream, stream_fields(sm, values), rx, bus, sm.message.name, counter)


def stream_fields(sm: StreamMap, values: Mapping[str, Any]) -> dict[str, Any]:
    """Mapped signal values -> the stream's SI field dict (the inverse is `commands.StreamEncoder`)."""
    fields: dict[str, Any] = {}
    for rs in sm.roles:
        v = values[rs.signal] * rs.factor
        fields[rs.role] = round(v) if rs.integer else float(v)
    if sm.kind.group is not None:
        name, members = sm.kind.group
        fields[name] = [fields.pop(m) for m in members]
    return fields
