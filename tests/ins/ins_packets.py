"""Hand-built VN-300 packets (protocol units: deg, gauss, kPa, ns) and a helper to run them through an InsCore."""

from __future__ import annotations

import itertools
from typing import Any

from schemas.messages import RawPacket
from services.common.timebase import NS_PER_S, gps_ns
from services.ins.core import InsCore
from services.ins.sources import RAW_KEY
from services.ins.vn300_encode import encode_packet

WEEK = 2400
T0 = gps_ns(WEEK, 100 * NS_PER_S)  # a whole GPS second
MS = 1_000_000
SOURCE = "vn300:test"
_RX = itertools.count(1)  # distinct receive times: the core skips an identical (rx_time_ns, bytes) chunk as an echo


def imu_packet(t: int = T0, accel=(1.5, -2.25, -9.75), gyro=(0.125, -0.25, 0.5), mag=(0.5, -0.25, 0.125),
               temp: float = 30.5, pres: float = 100.0) -> bytes:
    return encode_packet({
        ("common", "time_gps"): t,
        ("common", "imu"): (*accel, *gyro),
        ("imu", "uncomp_mag"): mag,
        ("imu", "temp"): temp,
        ("imu", "pres"): pres,
    })


def ins_packet(t: int = T0, ypr=(30.0, 1.5, -2.5), lla=(48.125, 11.5, 520.25), vel=(1.5, -0.5, 0.25),
               status: int = 0x0006, pos_u: float = 0.5, vel_u: float = 0.125) -> bytes:
    return encode_packet({
        ("common", "time_gps"): t,
        ("common", "yaw_pitch_roll"): ypr,
        ("common", "position"): lla,
        ("common", "velocity"): vel,
        ("common", "ins_status"): status,
        ("ins", "pos_u"): pos_u,
        ("ins", "vel_u"): vel_u,
    })


def fix(tow_ns: int, lla=(48.125, 11.5, 520.25), fix_type: int = 3, week: int = WEEK, vel=(1.5, -0.5, 0.25),
        pos_u=(0.5, 0.25, 1.0), num_sats: int = 11) -> dict[str, Any]:
    return {"tow": tow_ns, "week": week, "num_sats": num_sats, "fix": fix_type, "pos_lla": lla,
            "vel_ned": vel, "pos_u": pos_u}


def gnss_packet(t: int, fix1: dict[str, Any], fix2: dict[str, Any], yaw: float = 30.0, yaw_u: float = 0.25) -> bytes:
    fields: dict[tuple[str, str], Any] = {
        ("time", "time_gps"): t,
        ("attitude", "yaw_pitch_roll"): (yaw, 0.0, 0.0),
        ("attitude", "ypr_u"): (yaw_u, 0.5, 0.5),
    }
    for g, fx in (("gnss1", fix1), ("gnss2", fix2)):
        fields |= {(g, k): v for k, v in fx.items()}
    return encode_packet(fields)


def feed(core: InsCore, data: bytes, source: str = SOURCE) -> list:
    return list(core.handle(RAW_KEY, RawPacket(source=source, data=data, rx_time_ns=next(_RX))))


def of_key(outputs: list, key: str) -> list:
    return [m for k, m in outputs if k == key]
