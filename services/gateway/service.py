"""Builder of the gateway service: the core plus one `CanPort` per [interfaces.can.<bus>] (or a log replay).

Wiring: the DBC files are loaded here and handed to the core; the ports' writers are the node's Sink for the
core's CAN_TX outputs (`BusWriters`: commands go out on the bus they name), their `BusStatus` snapshots the
core's ``bus_health``, and the core's ``estimate_global`` into the ports as the raw
frames' stamp. Bus options: every key of [interfaces.can.<bus>] other than interface/channel/dbc is passed to
``can.Bus`` (e.g. ``bitrate``); an ``fsdloop`` bus gets host/port from [interfaces.canhub].

Restart: with [services.gateway] clock_state_file (a path; `fsd run` sets one in its run folder) the clock fit is
written there after every PPS (at most every SAVE_PERIOD_S, atomically) and read back at start, so a restarted
gateway publishes from its first frame (the core takes the fit if it is fresh: GatewayCore.restore_clock).
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from services.gateway.core import TABLES, GatewayCore, GatewaySection, GatewaySettings
from services.gateway.dbc_map import load_dbcs
from services.gateway.sources import BusStatus, BusWriters, CanPort, LogFileSource, merged_health
from services.runtime.carconfig import CarConfig
from services.runtime.config_section import load_section
from services.runtime.node import Emit, Sink, Source

BUS_KEYS = frozenset({"interface", "channel", "dbc"})
STATE_FILE_KEY = "services.gateway.clock_state_file"
SAVE_PERIOD_S = 0.5
log = logging.getLogger("fsd.gateway")


class ClockStateSaver:
    """A node Source that writes the core's `clock_state` to `path` whenever it changed (module doc)."""

    def __init__(self, core: GatewayCore, path: Path, period_s: float = SAVE_PERIOD_S) -> None:
        self.core, self.path, self.period_s = core, path, period_s
        self._saved: object = None

    def __call__(self, emit: Emit, stop: threading.Event) -> None:
        while not stop.wait(self.period_s):
            self.save()
        self.save()

    def save(self) -> None:
        state = self.core.clock_state  # replaced (never mutated) by the core's thread: a consistent snapshot
        if state is None or state is self._saved:
            return
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            tmp.write_text(json.dumps(state))
            tmp.replace(self.path)
        except OSError as e:
            log.warning("clock state not saved to %s: %s", self.path, e)
        self._saved = state


def load_clock_state(path: Path) -> dict[str, Any] | None:
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return state if isinstance(state, dict) else None


def bus_options(config: CarConfig, bus: str) -> dict[str, Any]:
    table = config.section(f"interfaces.can.{bus}")
    opts = {k: v for k, v in table.items() if k not in BUS_KEYS}
    if table["interface"] == "fsdloop":
        hub = config.section("interfaces.canhub")
        opts.setdefault("host", hub.get("host", "127.0.0.1"))
        opts.setdefault("port", hub.get("port"))
    return opts


def channel_map(config: CarConfig) -> dict[str, str]:
    """The car's channel names -> logical bus names, e.g. {"can0": "vehicle"} (for logs of the car)."""
    return {str(t["channel"]): bus for bus, t in config.section("interfaces.can").items()}


def build_core(settings: GatewaySettings, bus_health: Callable[[], Mapping[str, float]] | None = None) -> GatewayCore:
    """The core with its DBC files read (the only file I/O the core's inputs need)."""
    return GatewayCore(settings, load_dbcs(settings.dbc_paths), bus_health)


def build(config: CarConfig) -> tuple[GatewayCore, Sequence[Source | Sink]]:
    settings = GatewaySettings.from_config(config)
    buses = config.section("interfaces.can")
    section = load_section(config, "services.gateway", GatewaySection, skip=TABLES)
    if section.log_file:
        replay = LogFileSource(
            config.resolve_path("services.gateway.log_file"),
            set(buses),
            channel_map(config),
            speed=section.log_speed,
        )
        core = build_core(settings, merged_health({"log": replay.status}))
        replay.stamp_of = core.estimate_global
        return core, [replay]
    ports = {
        bus: CanPort(bus, t["interface"], t["channel"], bus_options(config, bus)) for bus, t in buses.items()
    }
    statuses: dict[str, BusStatus] = {bus: p.status for bus, p in ports.items()}
    core = build_core(settings, merged_health(statuses))
    for p in ports.values():
        p.stamp_of = core.estimate_global
    sources: list[Source | Sink] = [*ports.values(), BusWriters(ports)]
    if section.clock_state_file:
        path = config.resolve_path(STATE_FILE_KEY)
        state = load_clock_state(path)
        if state is not None:
            core.restore_clock(state)
        sources.append(ClockStateSaver(core, path))
    return core, sources
