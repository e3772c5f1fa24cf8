"""The ins service: `build(config) -> (InsCore, [the VN-300 source of [interfaces.vn300].kind])`."""

from __future__ import annotations

from collections.abc import Sequence

from services.ins.core import InsCore
from services.ins.sources import FileSource, SerialSource, UdpSource
from services.runtime.carconfig import CarConfig, ConfigError
from services.runtime.node import Source

SECTION = "interfaces.vn300"


def make_source(config: CarConfig) -> Source:
    kind = config.get(f"{SECTION}.kind", str)
    if kind == "serial":
        return SerialSource(
            config.get(f"{SECTION}.port", str),
            config.get(f"{SECTION}.baudrate", int, 921_600),
            config.get(f"{SECTION}.configure_outputs", bool, True),
        )
    if kind == "udp":
        host = config.get(f"{SECTION}.udp_host", str, "127.0.0.1")
        try:
            return UdpSource(config.get(f"{SECTION}.udp_port", int), host,
                             allow_remote=config.get(f"{SECTION}.udp_allow_remote", bool, False))
        except ValueError as e:
            raise ConfigError(f"{SECTION}.udp_host", str(e)) from None
    if kind == "file":
        return FileSource(config.resolve_path(f"{SECTION}.file"))
    raise ConfigError(f"{SECTION}.kind", f"expected serial, udp or file, got {kind!r}")


def build(config: CarConfig) -> tuple[InsCore, Sequence[Source]]:
    core = InsCore(imu_rotation=config.mounting("imu").rotation)
    return core, [make_source(config)]
