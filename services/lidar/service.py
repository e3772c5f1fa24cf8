"""Builder of the lidar service: `build(config) -> (LidarCore, sources)` (registry: services.lidar.service:build).

Sources: UDP sockets on [interfaces.ouster] host / lidar_port / imu_port (loopback by default), unless
[services.lidar] udp = false (offline processing). Metadata: [services.lidar] metadata (a JSON path, read here
and handed to the core) or the
RAW_OUSTER_META stream, which is latched (schemas.keys.LATCHED): a restarted lidar gets it from any node that holds
it (the simulator that published it, the recorder's peers) before its first packet, instead of rejecting every
packet as no_metadata until the sensor publishes again.
"""

from __future__ import annotations

from collections.abc import Sequence

from services.lidar.core import LidarCore
from services.lidar.settings import SECTION, LidarSettings, from_config
from services.lidar.sources import UdpPacketSource
from services.runtime.carconfig import CarConfig, ConfigError
from services.runtime.node import Source


def load_metadata(settings: LidarSettings) -> str | None:
    """The metadata file's JSON when [services.lidar] metadata names one (the core itself does no I/O)."""
    if settings.metadata_path is None:
        return None
    try:
        return settings.metadata_path.read_text()
    except OSError as e:
        raise ConfigError(f"{SECTION}.metadata", f"{settings.metadata_path}: {e.strerror or e}") from None


def build(config: CarConfig) -> tuple[LidarCore, Sequence[Source]]:
    settings = from_config(config)
    core = LidarCore(settings, metadata_json=load_metadata(settings))
    if not config.get(f"{SECTION}.udp", bool, True):
        return core, ()
    host = config.get("interfaces.ouster.host", str, "127.0.0.1")
    sources = [UdpPacketSource(host, config.get("interfaces.ouster.lidar_port", int, 7502), "lidar"),
               UdpPacketSource(host, config.get("interfaces.ouster.imu_port", int, 7503), "imu")]
    return core, sources
