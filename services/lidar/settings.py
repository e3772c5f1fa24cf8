"""The lidar service's settings: [services.lidar] of the car config (every key optional)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TypeVar

import numpy as np

from services.lidar.cluster import ClusterParams
from services.lidar.colour import ColourParams, default_classes
from services.lidar.cone_model import ConeCheck, PositionNoise
from services.lidar.ground import GroundParams
from services.lidar.motion import MOTION_SOURCES
from services.lidar.odometry import OdometryParams
from services.lidar.pipeline import PipelineParams
from services.lidar.timing import NS_PER_S, ClockParams
from services.runtime.align import AlignError, AlignParams
from services.runtime.carconfig import CarConfig, ConfigError
from services.runtime.config_section import check_keys, load_section

T = TypeVar("T")

SECTION = "services.lidar"


@dataclass(frozen=True)
class TrackParams:
    """[services.lidar.tracks]: colour evidence carried over scans per cone (services.lidar.tracks)."""

    enabled: bool = True  # needs motion != "none" (the odom pose of each scan)
    gate_m: float = 0.4  # a cone within this of a track's last position (odom) is that track's
    max_missed: int = 10  # scans without a match before a track ends
    max_evidence: float = 40.0  # effective points a track's summed scores are tempered to

    def __post_init__(self) -> None:
        if not (self.gate_m > 0 and self.max_missed >= 1 and self.max_evidence > 0):
            raise ValueError(f"bad track parameters {self}")


@dataclass(frozen=True, eq=False)
class LidarSettings:
    mount_xyz: np.ndarray
    mount_rotation: np.ndarray
    ground_z: float
    pipeline: PipelineParams = field(default_factory=PipelineParams)
    clock: ClockParams = field(default_factory=ClockParams)
    odometry: OdometryParams = field(default_factory=OdometryParams)
    align: AlignParams = field(default_factory=AlignParams)  # how long a scan may wait for its state
    tracks: TrackParams = field(default_factory=TrackParams)
    motion: str = "state"
    metadata_path: Path | None = None
    obstacles_every: int = 4  # publish every n-th non-ground point on LIDAR_OBSTACLES (0: none)
    min_columns: float = 0.5  # a scan with fewer received columns (fraction of the window) is dropped
    # packets held until the sensor metadata arrives (about 2.7 s of an OS1-64 at 1024x10: 640 lidar + 100 IMU
    # packets/s); beyond that the oldest held one is rejected no_metadata
    metadata_wait_packets: int = 2048

    def __post_init__(self) -> None:
        if self.motion not in MOTION_SOURCES:
            raise ValueError(f"motion source {self.motion!r} not one of {', '.join(MOTION_SOURCES)}")
        if self.metadata_wait_packets < 0:
            raise ValueError(f"metadata_wait_packets must be >= 0, got {self.metadata_wait_packets}")


# the keys of [services.lidar] itself (its tables are checked by their own loaders)
KEYS = ("motion", "metadata", "metadata_wait_packets", "udp", "max_range_m", "obstacles_every", "min_columns",
        "clock", "colour", "ground", "cluster", "check", "noise", "odometry", "align", "tracks")


def _params(cfg: CarConfig, key: str, cls: type[T]) -> T:
    return load_section(cfg, f"{SECTION}.{key}", cls)


def from_config(cfg: CarConfig, **overrides: object) -> LidarSettings:
    """[services.lidar] keys: motion, metadata, metadata_wait_packets, obstacles_every, min_columns, clock (mode,
    window_s, min_latency_ms; with mode "fixed" also offset_s, drift_ppm, ref_gps_s), odometry (enabled, voxel_m, ...),
    tracks (TrackParams: enabled, gate_m, max_missed, max_evidence),
    and the pipeline tables ground, cluster, check, noise (PositionNoise: range_std_m, ...), colour (blue,
    yellow, orange, white, black reflectivities; sigma_log, min_confidence, ...).

    Only [services.lidar], [mounting.lidar] and [vehicle] are read: the simulator's [sim.noise.lidar] and
    [sim.clocks] are its truth, not the product's assumption."""
    check_keys(cfg, SECTION, KEYS)
    m = cfg.mounting("lidar")
    ground_z = float(cfg.cad_to_body([0.0, 0.0, cfg.get("vehicle.ground_cad_z", float)])[2])
    s = cfg.section(SECTION)
    clock_t = dict(cfg.section(f"{SECTION}.clock"))
    mode = clock_t.pop("mode", "receive")
    clock = ClockParams(mode=mode, window_s=float(clock_t.pop("window_s", 2.0)),
                        min_latency_ns=round(float(clock_t.pop("min_latency_ms", 0.0)) * 1e6))
    # "fixed": the sensor's clock as configured here (sensor = GPS + offset + drift * (GPS - ref)); the keys are
    # allowed in the other modes too (ignored), so a config can keep the figures while it switches modes
    fixed = {k: clock_t.pop(k) for k in ("offset_s", "drift_ppm", "ref_gps_s") if k in clock_t}
    if mode == "fixed":
        if "offset_s" not in fixed:
            raise ConfigError(f"{SECTION}.clock.offset_s", 'missing: mode "fixed" needs offset_s (and drift_ppm, '
                                                          "ref_gps_s) here")
        vals = {k: cfg.get(f"{SECTION}.clock.{k}", float, 0.0) for k in ("offset_s", "drift_ppm", "ref_gps_s")}
        if vals["drift_ppm"] != 0.0 and "ref_gps_s" not in fixed:
            raise ConfigError(f"{SECTION}.clock.ref_gps_s", "missing: a drift needs the GPS time it counts from")
        clock = replace(clock, offset_ns=round(vals["offset_s"] * NS_PER_S), drift_ppm=vals["drift_ppm"],
                        ref_ns=round(vals["ref_gps_s"] * NS_PER_S))
    if clock_t:
        raise ConfigError(f"{SECTION}.clock", f"unknown keys {sorted(clock_t)}")
    colour_t = dict(cfg.section(f"{SECTION}.colour"))
    levels = {k: float(colour_t.pop(k)) for k in ("blue", "yellow", "orange", "white", "black") if k in colour_t}
    try:
        colour = ColourParams(classes=default_classes(**levels), **colour_t)
    except TypeError as e:
        raise ConfigError(f"{SECTION}.colour", str(e)) from None
    pipe = PipelineParams(
        max_range_m=cfg.get(f"{SECTION}.max_range_m", float, 40.0),
        ground=_params(cfg, "ground", GroundParams),
        cluster=_params(cfg, "cluster", ClusterParams),
        check=_params(cfg, "check", ConeCheck),
        noise=_params(cfg, "noise", PositionNoise),
        colour=colour)
    odo = _params(cfg, "odometry", OdometryParams)
    tracks = _params(cfg, "tracks", TrackParams)
    try:
        align = _params(cfg, "align", AlignParams)
    except AlignError as e:
        raise ConfigError(f"{SECTION}.align", str(e)) from None
    meta = s.get("metadata", "")
    kwargs: dict = dict(mount_xyz=m.xyz.copy(), mount_rotation=m.rotation.copy(), ground_z=ground_z,
                        pipeline=pipe, clock=clock, odometry=odo, align=align, tracks=tracks,
                        motion=cfg.get(f"{SECTION}.motion", str, "state"),
                        metadata_path=cfg.resolve_path(f"{SECTION}.metadata") if meta else None,
                        obstacles_every=cfg.get(f"{SECTION}.obstacles_every", int, 4),
                        min_columns=cfg.get(f"{SECTION}.min_columns", float, 0.5),
                        metadata_wait_packets=cfg.get(f"{SECTION}.metadata_wait_packets", int, 2048))
    kwargs.update(overrides)
    try:
        return LidarSettings(**kwargs)
    except ValueError as e:
        raise ConfigError(SECTION, str(e)) from None
