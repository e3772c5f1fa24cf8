"""The gateway core: raw CAN frames in, typed sensor messages stamped on the global time base out.

Input ``fsd/raw/can/<bus>`` (CanFrame, every configured bus) -> `CanDecoder` (DBC + mapping from the car
config) -> `ClockSync`, fed by the GNSS_PPS / GNSS_Time frames -> WheelSpeeds, SteeringAngle, BrakePressure,
OpticalVelocity with ``header.stamp`` = the measurement time: ``to_global(rx_time_ns) - latency`` of the stream
(config), never the publish time. Until the clock is synced (``clock_min_samples`` PPS samples, and a PPS
frame within ``holdover`` of the frame) sensor frames are DROPPED and counted ``unsynced``; GnssTime is
published from every valid GNSS_Time frame (its stamp is the labelled PPS edge itself, so it needs no sync).
Restart: ``clock_state`` (updated on every PPS) is the fit the shell stores; ``restore_clock(state)`` hands a
stored one back, taken at the first frame when fresh (`ClockSync.restore`; counted clock.restored /
clock.restore_stale), so a restarted gateway publishes from its first frame on.

Commands: ``fsd/cmd/can/<bus>`` (CanCommand) -> `command()` -> `CommandEncoder` with the allow-list from the
config -> the encoded CanFrame as an output on ``fsd/tx/can/<bus>`` (CAN_TX); refusals are counted by reason.
The node hands CAN_TX outputs to the shell's bus writer (a `services.runtime.node.Sink`: `BusWriters`), which
counts ``command.sent`` / ``command.send_failed``, and publishes them, so a recording holds every frame the car
was sent. The core stays pure: it gets its DBC databases loaded (`services.gateway.service.build_core`) and
``bus_health`` (bus error figures of the shell's sources, merged into ``details()``) injected.

Duplicates: the node subscribes with ``allowed_origin=REMOTE``, so its own raw publications do not come back to
it; a frame the bus repeats is the decoder's ``counter_repeat`` (its message counter did not advance).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from schemas import Header, Message, keys
from schemas import messages as m
from schemas.keys import Stream
from services.common.timebase import GPS_UTC_LEAP_S, NS_PER_S, gps_ns, unix_to_gps_ns
from services.gateway.clocksync import ClockSync, SyncQuality
from services.gateway.commands import CommandEncoder, CommandRefused
from services.gateway.dbc_map import DEFAULT_DBC_PATHS, DEFAULT_MAP, GatewayConfigError
from services.gateway.decoder import CanDecoder, Decoded
from services.runtime.carconfig import CarConfig
from services.runtime.config_section import load_section
from services.runtime.core import Output, ServiceCore

log = logging.getLogger("fsd.gateway")

@dataclass(frozen=True, slots=True)
class GatewaySection:
    """The scalar keys of [services.gateway], as written (`load_section`: unknown keys and wrong types are
    errors naming the key). Its tables, `streams` (the signal mapping) and `command_allow_list` (a list, or a
    table of lists per bus), are read by `GatewaySettings.from_config`."""

    latency_ms: float = 0.2  # receive -> measurement time of a stream without its own latency_ms
    pps_latency_ms: float = 0.0
    time_latency_ms: float = 0.0
    clock_window: int = 60  # PPS samples in the clock fit (at least 2 are used)
    clock_min_samples: int = 3  # PPS samples before sensor frames are published
    log_file: str = ""  # replay a CAN log instead of the buses (the service builder)
    log_speed: float = 1.0  # its pace: 1.0 the log's timing, 0 as fast as possible
    clock_state_file: str = ""  # where the clock fit is kept for a restart (the service builder)

    def __post_init__(self) -> None:
        for name in ("latency_ms", "pps_latency_ms", "time_latency_ms"):
            if not 0 <= getattr(self, name) < 1e6:
                raise ValueError(f"{name}: expected a non-negative number of milliseconds")
        for name in ("clock_window", "clock_min_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a positive integer")
        if self.log_speed < 0:
            raise ValueError("log_speed: expected >= 0")


TABLES = ("streams", "command_allow_list")  # the tables of [services.gateway] besides GatewaySection's keys
SERVICE_KEYS = frozenset({"latency_ms"})  # per-stream keys of [services.gateway.streams.*] that are not mapping
_DEFAULTS = GatewaySection()


def _wheels(f: dict[str, Any]) -> Message:
    return m.WheelSpeeds(omega=np.asarray(f["omega"], dtype=float))


def _steering(f: dict[str, Any]) -> Message:
    return m.SteeringAngle(angle=f["angle"])


def _brakes(f: dict[str, Any]) -> Message:
    return m.BrakePressure(front=f["front"], rear=f["rear"])


def _correvit(f: dict[str, Any]) -> Message:
    return m.OpticalVelocity(vx=f["vx"], vy=f["vy"], speed=f["speed"], angle=f["angle"])


# stream kind -> (output stream, builder from the decoded SI fields)
OUTPUTS: dict[str, tuple[Stream, Callable[[dict[str, Any]], Message]]] = {
    "wheels": (keys.WHEELS, _wheels),
    "steering": (keys.STEERING, _steering),
    "brakes": (keys.BRAKES, _brakes),
    "correvit": (keys.CORREVIT, _correvit),
}


@dataclass(frozen=True)
class GatewaySettings:
    """Everything the core needs from the car config (see `from_config` for the keys)."""

    dbc_paths: Mapping[str, Path] = field(default_factory=lambda: dict(DEFAULT_DBC_PATHS))
    mapping: Mapping[str, Any] = field(default_factory=lambda: DEFAULT_MAP)
    allow_list: Sequence[str | int] | Mapping[str, Sequence[str | int]] = ()
    latency_ns: Mapping[str, int] = field(default_factory=dict)
    default_latency_ns: int = round(_DEFAULTS.latency_ms * 1e6)
    pps_latency_ns: int = round(_DEFAULTS.pps_latency_ms * 1e6)
    time_latency_ns: int = round(_DEFAULTS.time_latency_ms * 1e6)
    clock_window: int = _DEFAULTS.clock_window
    clock_min_samples: int = _DEFAULTS.clock_min_samples
    holdover_ns: int = 5 * NS_PER_S

    @classmethod
    def from_config(cls, config: CarConfig) -> GatewaySettings:
        """[interfaces.can.<bus>].dbc, [services.gateway] (`GatewaySection`: latencies, clock; the allow-list)
        and [services.gateway.streams.<stream>] (the mapping; DEFAULT_MAP when absent)."""
        g = load_section(config, "services.gateway", GatewaySection, skip=TABLES)
        table = config.section("services.gateway")
        buses = config.section("interfaces.can")
        dbc_paths = {bus: config.resolve_path(f"interfaces.can.{bus}.dbc") for bus in buses}
        streams = table.get("streams") or DEFAULT_MAP
        if not isinstance(streams, Mapping) or not all(isinstance(v, Mapping) for v in streams.values()):
            raise GatewayConfigError("services.gateway.streams: expected one table per stream")
        mapping = {s: {k: v for k, v in e.items() if k not in SERVICE_KEYS} for s, e in streams.items()}
        latency = {s: _ms_to_ns(f"services.gateway.streams.{s}.latency_ms", e["latency_ms"])
                   for s, e in streams.items() if "latency_ms" in e}
        allow = table.get("command_allow_list", [])
        if not isinstance(allow, list | Mapping):
            raise GatewayConfigError("services.gateway.command_allow_list: expected a list or a table of lists")
        return cls(
            dbc_paths=dbc_paths,
            mapping=mapping,
            allow_list=allow,
            latency_ns=latency,
            default_latency_ns=round(g.latency_ms * 1e6),
            pps_latency_ns=round(g.pps_latency_ms * 1e6),
            time_latency_ns=round(g.time_latency_ms * 1e6),
            clock_window=max(2, g.clock_window),
            clock_min_samples=g.clock_min_samples,
        )


def _ms_to_ns(key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v < 1e6:
        raise GatewayConfigError(f"{key}: expected a non-negative number of milliseconds, got {v!r}")
    return round(v * 1e6)


def resolve_allow_list(
    allow: Sequence[str | int] | Mapping[str, Sequence[str | int]], dbcs: Mapping[str, Any]
) -> dict[str, list[str | int]]:
    """A flat list of message names applies to every bus whose DBC has the message (at least one must)."""
    if isinstance(allow, Mapping):
        return {bus: list(items) for bus, items in allow.items()}
    out: dict[str, list[str | int]] = {}
    for item in allow:
        found = [bus for bus, db in dbcs.items() if _has_message(db, item)]
        if not found:
            raise GatewayConfigError(f"services.gateway.command_allow_list: {item!r} is in no DBC")
        for bus in found:
            out.setdefault(bus, []).append(item)
    return out


def _has_message(db: Any, item: str | int) -> bool:
    try:
        db.get_message_by_frame_id(item) if isinstance(item, int) else db.get_message_by_name(item)
    except (KeyError, TypeError):
        return False
    return True


class GatewayCore(ServiceCore):
    name = "gateway"

    def __init__(
        self,
        settings: GatewaySettings,
        dbcs: Mapping[str, Any],
        bus_health: Callable[[], Mapping[str, float]] | None = None,
    ) -> None:
        """`dbcs`: bus -> cantools Database of `settings.dbc_paths`, loaded by the caller."""
        super().__init__()
        s = self.settings = settings
        self.decoder = CanDecoder(dbcs, s.mapping)
        try:
            self.commands = CommandEncoder(dbcs, resolve_allow_list(s.allow_list, dbcs))
        except CommandRefused as exc:
            raise GatewayConfigError(f"services.gateway.command_allow_list: {exc}") from None
        self.clock = ClockSync(
            window=s.clock_window,
            min_samples=s.clock_min_samples,
            pps_latency_ns=s.pps_latency_ns,
            time_latency_ns=s.time_latency_ns,
            holdover_ns=s.holdover_ns,
        )
        self._bus_health = bus_health
        self._kind = {name: e.get("kind", name) for name, e in s.mapping.items()}
        self._latency = {name: s.latency_ns.get(name, s.default_latency_ns) for name in s.mapping}
        self._quality: SyncQuality = self.clock.quality()
        self._pps_fit = False
        self._last_pps_rx: int | None = None
        self.clock_state: dict[str, Any] | None = None  # the fit to restart from, after each PPS
        self._restore: dict[str, Any] | None = None
        self.on(keys.RAW_CAN, self._on_frame)
        self.on(keys.CAN_COMMAND, self._on_command)

    # --- frames ---------------------------------------------------------------------------------------------
    def _on_frame(self, key: str, msg: Message) -> Sequence[Output]:
        if not isinstance(msg, m.CanFrame):
            self.reject("wrong_type", f"{key}: {type(msg).__name__}")
            return ()
        if key.rsplit("/", 1)[-1] != msg.bus:
            self.reject("bus_mismatch", f"frame of bus {msg.bus!r} on {key}")
            return ()
        if self._restore is not None:
            self._restore_at(msg.rx_time_ns)
        d = self.decoder.decode(msg.bus, msg.arbitration_id, msg.data, msg.rx_time_ns, msg.is_extended)
        if d is None:
            return ()
        kind = self._kind[d.stream]
        if kind == "pps":
            self.clock.on_pps(d.rx_time_ns, d.counter)
            self._last_pps_rx = d.rx_time_ns
            self._update_sync()
            state = self.clock.state()
            self.clock_state = None if state is None else {**state, "last_pps_rx_ns": d.rx_time_ns}
            return ()
        if kind == "gnss_time":
            self.clock.on_decoded(d)
            self._update_sync()
            return self._gnss_time(d)
        out = OUTPUTS.get(kind)
        if out is None:
            self.counts[f"unpublished.{d.stream}"] += 1
            return ()
        return self._sample(d, *out)

    def _sample(self, d: Decoded, stream: Stream, build: Callable[[dict[str, Any]], Message]) -> Sequence[Output]:
        if not self._synced_at(d.rx_time_ns):
            self.counts["unsynced"] += 1
            return ()
        stamp = self.clock.to_global(d.rx_time_ns) - self._latency[d.stream]
        if stamp < 0:
            self.reject("bad_stamp", f"{d.stream}: stamp {stamp} < 0")
            return ()
        msg = build(d.fields)
        msg.header = Header(stamp, 0, "")
        self.counts[f"out.{d.stream}"] += 1
        return [(stream.key(), msg)]

    def _gnss_time(self, d: Decoded) -> Sequence[Output]:
        f = d.fields
        if not f.get("valid", 1):
            self.counts["gnss_time_invalid"] += 1
            return ()
        try:
            stamp = gps_ns(f["week"], f["tow_ns"])
        except ValueError as exc:
            self.reject("gnss_time_range", str(exc))
            return ()
        msg = m.GnssTime(header=Header(stamp, 0, ""), week=f["week"], tow_ns=f["tow_ns"], leap_s=GPS_UTC_LEAP_S,
                         source="can")
        return [(keys.GNSS_TIME.key(), msg)]

    def restore_clock(self, state: dict[str, Any]) -> None:
        """A stored `clock_state`: used at the first frame if fresh (module doc)."""
        self._restore = state

    def _restore_at(self, rx_ns: int) -> None:
        state, self._restore = self._restore, None
        if state is not None and self.clock.restore(state, rx_ns):
            last = state.get("last_pps_rx_ns")
            self._last_pps_rx = int(last) if isinstance(last, int) else None
        self._update_sync()

    def _update_sync(self) -> None:
        self._quality = q = self.clock.quality()
        self._pps_fit = q.source == "pps" and q.n_samples > 0

    def _synced_at(self, rx_ns: int) -> bool:
        return (
            self._quality.synced
            and self._last_pps_rx is not None
            and rx_ns - self._last_pps_rx <= self.settings.holdover_ns
        )

    def estimate_global(self, rx_ns: int) -> int:
        """Best current global time of a receive time, for raw frame stamps. Before a PPS-based fit exists the
        host clock is read as Unix time (what a DCU without PTP runs): coarse, possibly a fraction of a second
        off, but in the right place of a recording rather than at the GPS epoch. Typed messages never use it."""
        if self._pps_fit:
            try:
                return max(0, self.clock.to_global(rx_ns))
            except Exception:  # called from source threads while the worker may be resetting the fit
                pass
        return max(0, unix_to_gps_ns(rx_ns))

    # --- commands -------------------------------------------------------------------------------------------
    def command(self, msg: m.CanCommand) -> m.CanFrame | None:
        """Encode an allow-listed command; None (counted under rejected.command.<reason>) when refused."""
        try:
            bus, ident, data = self.commands.encode({"bus": msg.bus, "message": msg.message, "signals": msg.signals})
        except CommandRefused as exc:
            self._refuse(exc.reason, str(exc))
            return None
        return m.CanFrame(header=Header(msg.header.stamp, 0, ""), bus=bus, arbitration_id=ident,
                          is_extended=ident > 0x7FF, is_fd=False, dlc=len(data), data=data, rx_time_ns=0)

    def _refuse(self, reason: str, detail: str) -> None:
        self.reject(f"command.{reason}", detail)
        n = self.counts[f"rejected.command.{reason}"]
        if n == 1 or n % 1000 == 0:
            log.warning("command refused (%d x %s): %s", n, reason, detail)

    def _on_command(self, key: str, msg: Message) -> Sequence[Output]:
        if not isinstance(msg, m.CanCommand):
            self.reject("wrong_type", f"{key}: {type(msg).__name__}")
            return ()
        if key.rsplit("/", 1)[-1] != msg.bus:
            self._refuse("bus_mismatch", f"command for bus {msg.bus!r} on {key}")
            return ()
        frame = self.command(msg)
        if frame is None:
            return ()
        self.counts["command.encoded"] += 1
        return [(keys.CAN_TX.key(frame.bus), frame)]

    # --- health ---------------------------------------------------------------------------------------------
    def details(self) -> dict[str, float]:
        q = self._quality
        out = {f"can.{k}": float(v) for k, v in dict(self.decoder.counters).items()}
        out.update({f"clock.{k}": float(v) for k, v in q.counters.items()})
        out.update({
            "clock.synced": float(q.synced),
            "clock.samples": float(q.n_samples),
            "clock.residual_rms_us": q.residual_rms_ns / 1e3,
            "clock.drift_ppm": float(q.drift_ppm),
            "clock.offset_s": q.offset_ns / 1e9,
        })
        out.update({f"command.refused.{k}": float(v) for k, v in dict(self.commands.refusals).items()})
        if self._bus_health is not None:
            out.update(self._bus_health())
        return out
