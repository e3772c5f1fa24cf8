"""The simulated VN-300 on the wire: sensor values (SI, project frames) -> binary packets, and two transports.

Wire convention (the ins core, `services.ins.core`, relies on it; the layouts live in
`services.ins.vn300_outputs`): three binary outputs, IMU rate 800 Hz,

- output 1, register 75, divisor 1 (800 Hz, IMU): common.time_gps, common.imu (UNCOMPENSATED accel + gyro:
  factory calibration only, no bias estimate of the VN-300's own filter), imu.uncomp_mag, imu.temp, imu.pres.
- output 2, register 76, divisor 2 (400 Hz, INS solution): common.time_gps, yaw_pitch_roll, position (LLA),
  velocity (NED), ins_status; ins.pos_u, ins.vel_u.
- output 3, register 77, divisor 80 (10 Hz, GNSS): time.time_gps; gnss1 and gnss2 {tow, week, num_sats, fix,
  pos_lla, vel_ned, pos_u}; attitude.yaw_pitch_roll + attitude.ypr_u. The binary protocol has no separate
  dual-antenna heading field, so by this project's convention output 3's attitude yaw IS the GNSS-compass
  heading (the 10 Hz dual-antenna solution) and ypr_u[0] its 1-sigma uncertainty.

Frames: the VN-300 is x forward, y right, z down (FRD), yaw from north clockwise; the project's body is FLU and
enu headings are from east counter-clockwise (yaw_vn = pi/2 - heading_enu). At rest the accelerometer reads
z = -g in FRD (specific force); the inputs here are body FLU (z = +g at rest). Pitch and roll are given in the
VectorNav convention (pitch nose-up positive, roll right-side-down positive). Units on the wire: deg, gauss,
kPa, ns; times are the global base (GPS ns since the GPS epoch) and fix times are written as week + tow.
"""

from __future__ import annotations

import ipaddress
import math
import os
import select
import socket
import tty
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.enums import GnssFixType
from services.common.timebase import week_tow
from services.ins.vn300_encode import PacketEncoder
from services.ins.vn300_outputs import OUTPUT_GNSS, OUTPUT_IMU, OUTPUT_INS

FRD_FLU = np.diag([1.0, -1.0, -1.0])  # its own inverse
INS_STATUS_TRACKING = 0x0002 | 0x0004  # mode 2 (tracking) | gnssFix
_DEG = 180.0 / math.pi


@dataclass(frozen=True, slots=True)
class GnssAntennaFix:
    """One receiver's fix. stamp_ns: the fix epoch on the global base; pos_std: 1-sigma north, east, down."""

    stamp_ns: int
    lat: float  # rad
    lon: float  # rad
    alt: float  # m, ellipsoidal
    vel_ned: Sequence[float]
    pos_std: Sequence[float]
    fix: int = int(GnssFixType.RTK_FIXED)
    num_sats: int = 14


def _yaw_deg(heading_enu: float) -> float:
    """enu heading [rad] -> VectorNav yaw in (-180, 180] deg."""
    y = math.remainder(math.pi / 2.0 - heading_enu, 2.0 * math.pi) * _DEG
    return 180.0 if y == -180.0 else y


class Vn300Wire:
    """Encodes the three outputs. imu_rotation: the IMU's mounting (sensor axes in body), identity on the car."""

    def __init__(self, imu_rotation: np.ndarray | None = None) -> None:
        rot = np.eye(3) if imu_rotation is None else np.asarray(imu_rotation, dtype=float)
        self._to_sensor = FRD_FLU @ rot.T  # body FLU -> VN-300 FRD
        self._imu = PacketEncoder(OUTPUT_IMU.keys)
        self._ins = PacketEncoder(OUTPUT_INS.keys)
        self._gnss = PacketEncoder(OUTPUT_GNSS.keys)

    def _frd(self, v: Sequence[float]) -> tuple[float, ...]:
        return tuple((self._to_sensor @ np.asarray(v, dtype=float)).tolist())

    def imu(
        self,
        stamp_ns: int,
        accel: Sequence[float],
        gyro: Sequence[float],
        mag: Sequence[float],
        temperature: float = 25.0,
        pressure: float = 101_325.0,
    ) -> bytes:
        """Output 1. accel: specific force [m/s^2], gyro [rad/s], mag [T], all body FLU; pressure [Pa]."""
        return self._imu.encode({
            ("common", "time_gps"): int(stamp_ns),
            ("common", "imu"): self._frd(accel) + self._frd(gyro),
            ("imu", "uncomp_mag"): tuple(v * 1e4 for v in self._frd(mag)),
            ("imu", "temp"): temperature,
            ("imu", "pres"): pressure / 1e3,
        })

    def ins(
        self,
        stamp_ns: int,
        lat: float,
        lon: float,
        alt: float,
        heading: float,
        pitch: float,
        roll: float,
        vel_ned: Sequence[float],
        pos_u: float,
        vel_u: float,
        status: int = INS_STATUS_TRACKING,
    ) -> bytes:
        """Output 2. lat/lon/heading/pitch/roll in rad (heading enu; pitch, roll VectorNav convention)."""
        return self._ins.encode({
            ("common", "time_gps"): int(stamp_ns),
            ("common", "yaw_pitch_roll"): (_yaw_deg(heading), pitch * _DEG, roll * _DEG),
            ("common", "position"): (lat * _DEG, lon * _DEG, alt),
            ("common", "velocity"): tuple(vel_ned),
            ("common", "ins_status"): int(status),
            ("ins", "pos_u"): pos_u,
            ("ins", "vel_u"): vel_u,
        })

    def gnss(
        self,
        stamp_ns: int,
        fix1: GnssAntennaFix,
        fix2: GnssAntennaFix,
        heading: float,
        heading_std: float,
        pitch: float = 0.0,
        roll: float = 0.0,
        pitch_roll_std: float = math.radians(0.03),
    ) -> bytes:
        """Output 3: both receivers' fixes and the compass heading (enu, rad) with its 1-sigma std [rad]."""
        values = {
            ("time", "time_gps"): int(stamp_ns),
            ("attitude", "yaw_pitch_roll"): (_yaw_deg(heading), pitch * _DEG, roll * _DEG),
            ("attitude", "ypr_u"): (heading_std * _DEG, pitch_roll_std * _DEG, pitch_roll_std * _DEG),
        }
        for group, fx in (("gnss1", fix1), ("gnss2", fix2)):
            week, tow = week_tow(fx.stamp_ns)
            values |= {
                (group, "tow"): tow,
                (group, "week"): week,
                (group, "num_sats"): int(fx.num_sats),
                (group, "fix"): int(fx.fix),
                (group, "pos_lla"): (fx.lat * _DEG, fx.lon * _DEG, fx.alt),
                (group, "vel_ned"): tuple(fx.vel_ned),
                (group, "pos_u"): tuple(fx.pos_std),
            }
        return self._gnss.encode(values)


class PtyWriter:
    """A pseudo-terminal standing in for the VN-300's serial port; the slave appears at `path` (a symlink).

    Writes never block: what the pty cannot take (no reader, reader too slow) is dropped and counted. `read()`
    returns what the service wrote to the port (its register commands).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: bytes pass unchanged
        os.set_blocking(self.master, False)
        self.device = os.ttyname(self._slave)
        if self.path.is_symlink() or self.path.exists():
            self.path.unlink()
        self.path.symlink_to(self.device)
        self.written = 0
        self.dropped = 0

    def write(self, data: bytes) -> int:
        """Write what fits now; returns the bytes written (the rest is dropped)."""
        try:
            n = os.write(self.master, data)
        except (BlockingIOError, OSError):
            n = 0
        self.written += n
        self.dropped += len(data) - n
        return n

    def read(self, timeout_s: float = 0.0, max_bytes: int = 65536) -> bytes:
        """Bytes the reader side wrote, waiting up to timeout_s for the first."""
        ready, _, _ = select.select([self.master], [], [], timeout_s)
        if not ready:
            return b""
        try:
            return os.read(self.master, max_bytes)
        except (BlockingIOError, OSError):
            return b""

    def close(self) -> None:
        if self.path.is_symlink() and os.readlink(self.path) == self.device:
            self.path.unlink()
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> PtyWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class UdpWriter:
    """VN-300 bytes as UDP datagrams to a loopback port; send errors (nobody listening) are dropped, counted."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        if not ipaddress.ip_address(host).is_loopback:
            raise ValueError(f"UdpWriter sends to loopback only, not {host}")
        self.addr = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sent = 0
        self.dropped = 0

    def write(self, data: bytes) -> int:
        try:
            n = self.sock.sendto(data, self.addr)
        except OSError:
            n = 0
        self.sent += n
        self.dropped += len(data) - n
        return n

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> UdpWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
