"""The simulated Ouster OS1-64: sweeps as LEGACY lidar packets, IMU packets, metadata JSON, a loopback sender.

Timing: a sweep starting at global time t0 (the time of measurement column 0) has column c at
t0 + c * period / W (integer ns, floor), period = 1 s / frequency of the lidar mode. Each column is cast from
the vehicle pose at its own time (`pose_at`). Packets carry the time in the sensor's own clock (`SensorClock`).
frame_id counts sweeps (u16, wraps).

The IMU packet gives the specific force and rate of the sensor's IMU (lever arm of the rigid, planar car:
imu_to_sensor_transform and the mounting) in the IMU's axes, with white noise.
"""

from __future__ import annotations

import ipaddress
import math
import socket
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from services.lidar.ouster_meta import LIDAR_MODES, MetadataError, SensorInfo, nominal_sensor_info
from services.lidar.ouster_packets import PacketFormat, encode_imu_packet, encode_lidar_packets
from services.runtime.carconfig import CarConfig, ConfigError, load
from services.sim.lidar_model import DetectionParams, Hits, RayGeometry, cast, detect, validate_colours

NS_PER_S = 1_000_000_000
IMU_RATE_HZ = 100.0
GRAVITY = 9.80665
METADATA_KEY = "sim.lidar_metadata"  # car config key: beam-table JSON, relative to the config file's folder
NOMINAL = "nominal"  # that key's (or metadata_path's) value for the design beam tables of nominal_sensor_info
LOOPBACK_NAMES = {"localhost": "127.0.0.1"}

PoseAt = Callable[[int], tuple[float, float, float]]
PosesAt = Callable[[np.ndarray], np.ndarray]  # vectorised PoseAt: int64 times (N,) -> (N, 3) poses


class LidarSimError(ValueError):
    """Bad configuration or input of the simulated LiDAR (non-loopback host, bad pose, clock underflow)."""


@dataclass(frozen=True)
class SensorClock:
    """A device clock: sensor_ns = t + offset + drift_ppm * 1e-6 * (t - ref_ns), t on the global time base.

    `ref_ns` is the global instant at which the clock is off by exactly `offset_ns`."""

    offset_ns: int = 0
    drift_ppm: float = 0.0
    ref_ns: int = 0

    def to_sensor(self, t_ns: int | np.ndarray) -> np.ndarray:
        t = np.asarray(t_ns, dtype=np.int64)
        drift = np.rint((t - self.ref_ns).astype(np.float64) * (self.drift_ppm * 1e-6)).astype(np.int64)
        out = t + self.offset_ns + drift
        if np.any(out < 0):
            raise LidarSimError(f"sensor clock before its zero at global time {int(np.min(t))} ns")
        return out.astype(np.uint64)

    def to_global(self, sensor_ns: int | np.ndarray) -> np.ndarray:
        """Inverse of to_sensor (to within 1 ns)."""
        s = np.asarray(sensor_ns).astype(np.int64)
        rate = 1.0 + self.drift_ppm * 1e-6
        return self.ref_ns + np.rint((s - self.offset_ns - self.ref_ns).astype(np.float64) / rate).astype(np.int64)


def sensor_info_for_mode(lidar_mode: str, metadata_path: str | Path, key: str | None = None) -> SensorInfo:
    """The OS1-64 beam tables of the metadata JSON `metadata_path` (the car config's `sim.lidar_metadata`,
    deploy/ouster/ by default) in the requested lidar mode, LEGACY profile, all columns; `metadata_path` =
    "nominal" gives the design values of `nominal_sensor_info` instead. The pixel shifts of another width are
    the file's scaled by W / W_file (they only serve destaggering).

    A missing, unreadable or invalid file raises an error naming it, and the config key `key` it came from
    (then a ConfigError), never a fallback to the nominal tables."""
    if lidar_mode not in LIDAR_MODES:
        raise LidarSimError(f"lidar mode {lidar_mode!r} not supported by an OS1 (known: {', '.join(LIDAR_MODES)})")
    if str(metadata_path) == NOMINAL:
        return nominal_sensor_info(lidar_mode)
    path = Path(metadata_path)
    try:
        base = SensorInfo.from_json(path.read_text())
    except (OSError, UnicodeDecodeError, MetadataError) as e:
        reason = (e.strerror if isinstance(e, OSError) else None) or e
        problem = f"cannot read the LiDAR beam tables {path}: {reason}"
        if key is not None:
            raise ConfigError(key, problem) from e
        raise LidarSimError(problem) from e
    w = int(lidar_mode.split("x")[0])
    shift = tuple(int(v) for v in np.rint(np.asarray(base.pixel_shift_by_row) * w / base.columns_per_frame))
    return replace(base, lidar_mode=lidar_mode, columns_per_frame=w, pixel_shift_by_row=shift,
                   column_window=(0, w - 1), udp_profile_lidar="LEGACY", columns_per_packet=16)


def metadata_from_config(cfg: CarConfig) -> str | Path:
    """The beam-table file named by `sim.lidar_metadata` (resolved against the config file's folder), or
    "nominal"; the key is required."""
    value = cfg.get(METADATA_KEY, str)
    if value == NOMINAL:
        return NOMINAL
    if not value.strip():
        raise ConfigError(METADATA_KEY, f'empty; give a metadata JSON path relative to the config file or "{NOMINAL}"')
    return cfg.resolve_path(METADATA_KEY)


@dataclass(frozen=True, eq=False)
class LidarSimConfig:
    """Everything the simulated sensor needs; `from_car_config` reads it from deploy/car.toml (the beam tables
    from the file `sim.lidar_metadata` names, unless metadata_path is given)."""

    info: SensorInfo
    mount_xyz: np.ndarray  # sensor frame origin in body [m]
    mount_rotation: np.ndarray  # sensor axes in body
    ground_z: float  # road surface in body [m]
    detection: DetectionParams = field(default_factory=DetectionParams)
    clock: SensorClock = field(default_factory=SensorClock)
    cull_m: float = 40.0
    accel_std_mps2: float = 0.02  # IMU white noise per sample at 100 Hz
    gyro_std_radps: float = 0.002

    def __post_init__(self) -> None:
        if self.info.udp_profile_lidar != "LEGACY":
            raise LidarSimError(f"the simulator writes LEGACY packets, not {self.info.udp_profile_lidar}")
        if not (self.cull_m > 0 and self.accel_std_mps2 >= 0 and self.gyro_std_radps >= 0):
            raise LidarSimError("cull_m must be > 0 and IMU noise >= 0")

    @classmethod
    def from_car_config(cls, cfg: CarConfig | None = None, lidar_mode: str = "1024x10",
                        metadata_path: str | Path | None = None, clock_ref_ns: int = 0,
                        **overrides: object) -> LidarSimConfig:
        cfg = cfg or load()
        m = cfg.mounting("lidar")
        ground = float(cfg.cad_to_body([0.0, 0.0, cfg.get("vehicle.ground_cad_z", float)])[2])
        det = DetectionParams(range_std_m=cfg.get("sim.noise.lidar.range_std_m", float, 0.015),
                              dropout=cfg.get("sim.noise.lidar.dropout", float, 0.02))
        clock = SensorClock(offset_ns=round(cfg.get("sim.clocks.ouster_offset_s", float, 0.0) * NS_PER_S),
                            drift_ppm=cfg.get("sim.clocks.ouster_drift_ppm", float, 0.0), ref_ns=clock_ref_ns)
        kwargs: dict = {"detection": det, "clock": clock, **overrides}
        if metadata_path is None:
            info = sensor_info_for_mode(lidar_mode, metadata_from_config(cfg), key=METADATA_KEY)
        else:
            info = sensor_info_for_mode(lidar_mode, metadata_path)
        return cls(info=info, mount_xyz=m.xyz.copy(),
                   mount_rotation=m.rotation.copy(), ground_z=ground, **kwargs)


class TruthLike(Protocol):
    yaw_rate: float
    ax: float
    ay: float


class LidarSim:
    """One simulated sensor over a fixed cone layout (enu xy, ConeColour codes). Deterministic for a seed."""

    def __init__(self, config: LidarSimConfig | CarConfig, cones_xy: np.ndarray, colours: Iterable[int],
                 seed: int = 0) -> None:
        self.config = config if isinstance(config, LidarSimConfig) else LidarSimConfig.from_car_config(config)
        cfg = self.config
        self.info = cfg.info
        self.cones_xy = np.asarray(cones_xy, dtype=float).reshape(-1, 2)
        self.colours = validate_colours(np.asarray(list(colours), dtype=np.int64))
        if len(self.colours) != len(self.cones_xy) or not np.all(np.isfinite(self.cones_xy)):
            raise LidarSimError(f"{len(self.cones_xy)} cone positions (finite) need as many colours, "
                                f"got {len(self.colours)}")
        self.geometry = RayGeometry(cfg.info, cfg.mount_xyz, cfg.mount_rotation, cfg.ground_z)
        self.format = PacketFormat(cfg.info)
        lidar_seq, imu_seq = np.random.SeedSequence(seed).spawn(2)
        self._rng = np.random.default_rng(lidar_seq)
        self._imu_rng = np.random.default_rng(imu_seq)
        self.frame_id = 0
        self.period_ns = NS_PER_S // cfg.info.frequency_hz
        w = cfg.info.columns_per_frame
        self._col_offsets = np.arange(w, dtype=np.int64) * self.period_ns // w
        imu_tf = cfg.info.imu_to_sensor_transform
        self._imu_rot = cfg.mount_rotation @ imu_tf[:3, :3]  # IMU axes in body
        self._imu_xyz = cfg.mount_xyz + cfg.mount_rotation @ (imu_tf[:3, 3] * 1e-3)
        self.last_hits: Hits | None = None

    # --- lidar -----------------------------------------------------------------------------------------------
    def column_times(self, t0_ns: int) -> np.ndarray:
        """Global time (ns) of each measurement column of a sweep starting at t0_ns."""
        return int(t0_ns) + self._col_offsets

    def column_poses(self, t0_ns: int, pose_at: PoseAt, poses_at: PosesAt | None = None) -> np.ndarray:
        """(W, 3) poses of the sweep's columns, from `poses_at` (all at once) if given, else from `pose_at`."""
        try:
            if poses_at is not None:
                poses = np.asarray(poses_at(self.column_times(t0_ns)), dtype=float)
            else:
                poses = np.array([pose_at(int(t)) for t in self.column_times(t0_ns)], dtype=float)
        except (TypeError, ValueError) as exc:
            raise LidarSimError(f"pose_at must return (x, y, yaw): {exc}") from None
        if poses.shape != (self.info.columns_per_frame, 3) or not np.all(np.isfinite(poses)):
            raise LidarSimError("pose_at must return three finite numbers (x, y, yaw)")
        return poses

    def sweep(self, t0_ns: int, pose_at: PoseAt, poses_at: PosesAt | None = None) -> list[bytes]:
        """Cast, detect and encode one sweep; returns its packets in measurement-id order. `poses_at`: the
        same poses as `pose_at`, for all columns in one call (faster)."""
        times = self.column_times(t0_ns)
        stamps = self.config.clock.to_sensor(times)
        hits = cast(self.geometry, self.column_poses(t0_ns, pose_at, poses_at), self.cones_xy, self.colours,
                    self.config.cull_m)
        self.last_hits = hits
        range_mm, refl, signal = detect(hits, self.config.detection, self._rng)
        near_ir = np.rint(refl * 0.5).astype(np.uint16)  # ambient light, proportional to the surface's albedo
        n = self.info.packets_per_frame * self.info.columns_per_packet
        packets = encode_lidar_packets(self.format, frame_id=self.frame_id, timestamps=stamps[:n],
                                       measurement_ids=np.arange(n), range_mm=range_mm[:, :n],
                                       reflectivity=refl[:, :n], signal=signal[:, :n], near_ir=near_ir[:, :n])
        self.frame_id = (self.frame_id + 1) & 0xFFFF
        return packets

    def metadata_json(self) -> str:
        return self.info.to_json()

    # --- imu -------------------------------------------------------------------------------------------------
    def imu_specific_force(self, truth: TruthLike, yaw_accel: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free (specific force m/s^2, rate rad/s) in the IMU's axes for a planar rigid-body truth."""
        r = float(truth.yaw_rate)
        px, py, _ = self._imu_xyz
        f_body = np.array([truth.ax - r * r * px - yaw_accel * py, truth.ay - r * r * py + yaw_accel * px, GRAVITY])
        w_body = np.array([0.0, 0.0, r])
        return self._imu_rot.T @ f_body, self._imu_rot.T @ w_body

    def imu_packet(self, t_ns: int, truth: TruthLike, yaw_accel: float = 0.0) -> bytes:
        """48 B LEGACY IMU packet for global time t_ns (all three stamps in the sensor clock)."""
        acc, gyro = self.imu_specific_force(truth, yaw_accel)
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyro))):
            raise LidarSimError("truth holds non-finite values")
        acc = acc + self.config.accel_std_mps2 * self._imu_rng.standard_normal(3)
        gyro = gyro + self.config.gyro_std_radps * self._imu_rng.standard_normal(3)
        ts = int(self.config.clock.to_sensor(t_ns))
        return encode_imu_packet(ts, ts, ts, acc, gyro)


def loopback_host(host: str) -> str:
    """The numeric loopback address for `host`; LidarSimError for anything else."""
    addr = LOOPBACK_NAMES.get(host, host)
    try:
        ip = ipaddress.ip_address(addr)
    except ValueError:
        raise LidarSimError(f"host {host!r} is not a loopback address") from None
    if not ip.is_loopback or ip.version != 4:
        raise LidarSimError(f"host {host!r} is not an IPv4 loopback address; the simulator sends to 127.0.0.0/8 only")
    return str(ip)


class UdpPacketSender:
    """Sends the simulated sensor's packets over UDP to a loopback host (the live mode)."""

    def __init__(self, host: str = "127.0.0.1", lidar_port: int = 7502, imu_port: int = 7503) -> None:
        self.host = loopback_host(host)
        for port in (lidar_port, imu_port):
            if not 0 < port <= 65535:
                raise LidarSimError(f"port {port} out of range")
        self.lidar_addr = (self.host, lidar_port)
        self.imu_addr = (self.host, imu_port)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = {"lidar": 0, "imu": 0}

    def send_lidar(self, packets: Iterable[bytes]) -> None:
        for pkt in packets:
            self._sock.sendto(pkt, self.lidar_addr)
            self.sent["lidar"] += 1

    def send_imu(self, packet: bytes) -> None:
        self._sock.sendto(packet, self.imu_addr)
        self.sent["imu"] += 1

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> UdpPacketSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def imu_times(t_start_ns: int, t_end_ns: int, rate_hz: float = IMU_RATE_HZ) -> np.ndarray:
    """Global times of the IMU samples in [t_start, t_end) on the grid k / rate_hz."""
    step = NS_PER_S / rate_hz
    k0, k1 = math.ceil(t_start_ns / step), math.ceil(t_end_ns / step)
    return np.rint(np.arange(k0, k1) * step).astype(np.int64)
