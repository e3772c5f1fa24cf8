"""Builder of the gateway service: the core plus one `CanPort` per [interfaces.can.<bus>] (or a log replay).

Wiring: the ports' writers are injected into the core as its ``send`` (commands go out on the bus they name),
their `BusStatus` snapshots as ``bus_health``, and the core's ``estimate_global`` into the ports as the raw
frames' stamp. Bus options: every key of [interfaces.can.<bus>] other than interface/channel/dbc is passed to
``can.Bus`` (e.g. ``bitrate``); an ``fsdloop`` bus gets host/port from [interfaces.canhub].
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from services.gateway.core import GatewayCore, GatewaySettings
from services.gateway.sources import BusStatus, BusWriters, CanPort, LogFileSource, merged_health
from services.runtime.carconfig import CarConfig
from services.runtime.node import Source

BUS_KEYS = frozenset({"interface", "channel", "dbc"})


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


def build(config: CarConfig) -> tuple[GatewayCore, Sequence[Source]]:
    settings = GatewaySettings.from_config(config)
    buses = config.section("interfaces.can")
    log_file = config.get("services.gateway.log_file", str, "")
    if log_file:
        replay = LogFileSource(
            config.resolve_path("services.gateway.log_file"),
            set(buses),
            channel_map(config),
            speed=config.get("services.gateway.log_speed", float, 1.0),
        )
        core = GatewayCore(settings, send=None, bus_health=merged_health({"log": replay.status}))
        replay.stamp_of = core.estimate_global
        return core, [replay]
    ports = {
        bus: CanPort(bus, t["interface"], t["channel"], bus_options(config, bus)) for bus, t in buses.items()
    }
    statuses: dict[str, BusStatus] = {bus: p.status for bus, p in ports.items()}
    core = GatewayCore(settings, send=BusWriters(ports), bus_health=merged_health(statuses))
    for p in ports.values():
        p.stamp_of = core.estimate_global
    return core, list(ports.values())
