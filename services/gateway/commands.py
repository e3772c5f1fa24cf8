"""The reverse path: physical values -> CAN frames, with rolling counters and CRCs filled in.

`CommandEncoder` encodes driverless commands for the car, but only for allow-listed messages; every refusal
raises `CommandRefused` and is counted by reason. `StreamEncoder.encode_stream` is the exact inverse of the
decoder's mapping, so the simulator writes the frames the car writes.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping
from typing import Any

from cantools.database import Database, Message

from services.gateway.dbc_map import DEFAULT_MAP, Protection, compile_mapping, message_protection
from services.gateway.decoder import frame_crc

DEFAULT_ALLOW_LIST: dict[str, list[str | int]] = {
    "vehicle": ["DV_Throttle", "DV_Steer", "DV_Brake", "DV_Shift", "DV_Status"],
}


class EncodeError(ValueError):
    """Values that cannot be put on the wire (missing, unknown or out-of-range signals)."""


class CommandRefused(ValueError):
    """A command that was not encoded; `reason` is the counter key in `CommandEncoder.refusals`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class FrameEncoder:
    """Encodes physical signal values of one message, managing its rolling counter and CRC."""

    def __init__(self) -> None:
        self._counters: dict[tuple[str, int], int] = {}

    def encode(self, bus: str, message: Message, protection: Protection, values: Mapping[str, Any]) -> bytes:
        managed = {s.name for s in (protection.counter, protection.checksum) if s is not None}
        known = {s.name for s in message.signals}
        unknown = sorted(set(values) - known)
        if unknown:
            raise EncodeError(f"{message.name}: unknown signal {unknown[0]!r}")
        full: dict[str, Any] = {}
        for sig in message.signals:
            if sig.name in managed:
                full[sig.name] = 0
            elif sig.name in values:
                full[sig.name] = values[sig.name]
            else:
                raise EncodeError(f"{message.name}: signal {sig.name!r} not given")
        key = (bus, message.frame_id)
        if protection.counter is not None:
            full[protection.counter.name] = (self._counters.get(key, -1) + 1) % protection.counter_modulus
        try:
            data = bytearray(message.encode(full, scaling=True, padding=False, strict=True))
        except Exception as exc:  # cantools: EncodeError / ValueError / TypeError on bad values
            raise EncodeError(f"{message.name}: {exc}") from None
        if protection.counter is not None:
            self._counters[key] = full[protection.counter.name]
        if protection.checksum is not None:
            b = protection.checksum_byte
            data[b] = frame_crc(message.frame_id, bool(message.is_extended_frame), bytes(data), b)
        return bytes(data)


class CommandEncoder:
    """Encodes {bus, message (name or id), signals} commands for allow-listed messages only.

    `allow_list` maps bus -> message names or frame ids. `refusals` counts refusals by reason:
    malformed, unknown_bus, unknown_message, not_allowed, bad_signals. `sent` counts encodes per message.
    """

    def __init__(self, dbcs: Mapping[str, Database], allow_list: Mapping[str, Iterable[str | int]]) -> None:
        self._dbcs = dict(dbcs)
        self._allowed: set[tuple[str, int]] = set()
        for bus, items in allow_list.items():
            for item in items:
                msg = self._lookup(bus, item)
                if msg is None:
                    raise CommandRefused("unknown_message", f"allow_list[{bus!r}]: {item!r} not in the DBC")
                self._allowed.add((bus, msg.frame_id))
        self._frames = FrameEncoder()
        self.refusals: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()

    def _lookup(self, bus: str, item: Any) -> Message | None:
        db = self._dbcs.get(bus)
        if db is None:
            return None
        try:
            return db.get_message_by_frame_id(item) if isinstance(item, int) else db.get_message_by_name(item)
        except (KeyError, TypeError):
            return None

    def _refuse(self, reason: str, detail: str) -> CommandRefused:
        self.refusals[reason] += 1
        return CommandRefused(reason, detail)

    def encode(self, command: Mapping[str, Any]) -> tuple[str, int, bytes]:
        """-> (bus, arbitration id, data); raises `CommandRefused` (counted) when not allowed or invalid."""
        if not isinstance(command, Mapping) or not isinstance(command.get("signals", {}), Mapping):
            raise self._refuse("malformed", f"command must be a table with a signals table, got {command!r}")
        bus, ident = command.get("bus"), command.get("message")
        if not isinstance(bus, str) or bus not in self._dbcs:
            raise self._refuse("unknown_bus", f"bus {bus!r}")
        msg = self._lookup(bus, ident)
        if msg is None:
            raise self._refuse("unknown_message", f"{ident!r} not in the DBC of {bus}")
        if (bus, msg.frame_id) not in self._allowed:
            raise self._refuse("not_allowed", f"{msg.name} ({msg.frame_id:#x}) on {bus} is not allow-listed")
        try:
            data = self._frames.encode(bus, msg, message_protection(msg), command.get("signals", {}))
        except EncodeError as exc:
            raise self._refuse("bad_signals", str(exc)) from None
        self.sent[msg.name] += 1
        return bus, msg.frame_id, data


class StreamEncoder:
    """Inverse of the decoder mapping: stream fields (SI) -> the car's frame for that stream."""

    def __init__(self, dbcs: Mapping[str, Database], mapping: Mapping[str, Any] = DEFAULT_MAP) -> None:
        self.streams = compile_mapping(mapping, dbcs)
        self._frames = FrameEncoder()

    def encode_stream(
        self, stream: str, fields: Mapping[str, Any], extra: Mapping[str, Any] | None = None
    ) -> tuple[str, int, bytes]:
        """-> (bus, arbitration id, data). `extra` gives DBC values of signals that are unmapped or whose
        optional field is left out (default: 0, or the DBC minimum when that is above 0).
        Raises `EncodeError` for an unknown stream, missing fields or values out of range."""
        sm = self.streams.get(stream)
        if sm is None:
            raise EncodeError(f"unknown stream {stream!r} (mapped: {sorted(self.streams)})")
        flat = dict(fields)
        if sm.kind.group is not None:
            name, members = sm.kind.group
            group = flat.pop(name, None)
            if not isinstance(group, list | tuple) or len(group) != len(members):
                raise EncodeError(f"{stream}: field {name!r} must hold {len(members)} values")
            flat.update(zip(members, group, strict=True))
        values: dict[str, Any] = {}
        for rs in sm.roles:
            if rs.role not in flat:
                if rs.role in sm.kind.optional:
                    continue
                raise EncodeError(f"{stream}: field {rs.role!r} not given")
            try:
                values[rs.signal] = flat[rs.role] / rs.factor
            except TypeError:
                raise EncodeError(f"{stream}: field {rs.role!r} is not a number: {flat[rs.role]!r}") from None
        prot = sm.protection
        managed = {s.name for s in (prot.counter, prot.checksum) if s is not None}
        for sig in sm.message.signals:
            if sig.name not in values and sig.name not in managed:
                default = 0 if sig.minimum is None or sig.minimum <= 0 else sig.minimum
                values[sig.name] = (extra or {}).get(sig.name, default)
        return sm.bus, sm.message.frame_id, self._frames.encode(sm.bus, sm.message, prot, values)
