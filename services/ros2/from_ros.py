"""ROS 2 messages (rosbags objects) -> schema messages: one pure function per type (no I/O, no state).

Each takes the stamp to give the message (GPS ns, the caller's conversion of the header stamp) and, where the
ROS message's frame is not the schema's, the rotation `r` that turns the message frame's axes into the
schema frame's (body for the IMU, the Correvit's and the LiDAR's own frames). A message that cannot be
converted raises ConvertError with the reason; a message that carries nothing (a NavSatFix without a fix, a CAN
error frame) gives None.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from schemas import messages as m
from schemas.codec import Header
from schemas.enums import GnssFixType
from services.common.errors import InputError
from services.common.geodesy import EnuFrame, lla_to_ecef
from services.foxglove.geometry import quaternion_yaw

# sensor_msgs/NavSatStatus.status -> the fix type it stands for (NO_FIX: no message)
NAV_STATUS_FIX = {0: GnssFixType.FIX_3D, 1: GnssFixType.SBAS, 2: GnssFixType.RTK_FIXED}
# sensor_msgs/PointField.datatype -> numpy type
POINT_FIELD_DTYPE = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
INTENSITY_FIELDS = ("intensity", "reflectivity", "i")
RING_FIELDS = ("ring", "channel", "line")
TIME_FIELDS = ("t", "time", "timestamp", "time_stamp", "offset_time")
MIN_SPEED_SLIP = 0.5  # below this the truth's slip angle is 0 (atan2 of noise)


class ConvertError(InputError):
    """A ROS message this conversion cannot take (a big-endian cloud, a cloud without x/y/z, a fix without a
    covariance and no default): the import names the topic."""


def _vec(v: Any) -> np.ndarray:
    return np.array([float(v.x), float(v.y), float(v.z)])


def _header(stamp: int, frame: str) -> Header:
    return Header(stamp=int(stamp), frame=frame)


def imu(ros: Any, stamp: int, r: np.ndarray) -> m.Imu:
    """sensor_msgs/Imu -> Imu in body (the message's axes turned by r); no magnetometer, no temperature."""
    return m.Imu(header=_header(stamp, "body"), accel=r @ _vec(ros.linear_acceleration),
                 gyro=r @ _vec(ros.angular_velocity), mag=np.full(3, math.nan), temperature=math.nan)


def fix_std(ros: Any, default_std: Sequence[float] | None) -> np.ndarray:
    """1-sigma north, east, down of a NavSatFix (its covariance is east, north, up), else the default."""
    cov = np.asarray(ros.position_covariance, float)
    if int(ros.position_covariance_type) != 0 and cov.size == 9 and np.isfinite(cov).all():
        e, n, u = (math.sqrt(max(float(cov[i]), 0.0)) for i in (0, 4, 8))
        return np.array([n, e, u])
    if default_std is None:
        raise ConvertError("NavSatFix without a position covariance, and the map gives no pos_std_m")
    return np.asarray(default_std, float)


def gnss_fix(ros: Any, stamp: int, antenna: int, enu: EnuFrame | None,
             default_std: Sequence[float] | None = None) -> m.GnssFix | None:
    """sensor_msgs/NavSatFix -> one antenna's GnssFix (enu relative to the origin; NaN without one); None for
    a message without a fix. Velocity and satellites are not in a NavSatFix: NaN and 0."""
    fix = NAV_STATUS_FIX.get(int(ros.status.status))
    if fix is None:
        return None
    lat, lon, alt = math.radians(float(ros.latitude)), math.radians(float(ros.longitude)), float(ros.altitude)
    if not all(math.isfinite(v) for v in (lat, lon, alt)):
        raise ConvertError(f"NavSatFix with a non-finite position ({ros.latitude}, {ros.longitude}, {ros.altitude})")
    pos = enu.to_enu(lat, lon, alt) if enu is not None else np.full(3, math.nan)
    return m.GnssFix(header=_header(stamp, "enu"), antenna=antenna, lat=lat, lon=lon, alt=alt,
                     enu=np.asarray(pos, float), pos_std=fix_std(ros, default_std), vel_ned=np.full(3, math.nan),
                     fix=fix, num_sats=0)


def enu_reference(lat: float, lon: float, alt: float, stamp: int) -> m.EnuReference:
    """The ENU origin (rad, rad, m) as the ins publishes it."""
    return m.EnuReference(header=_header(stamp, "ecef"), lat=lat, lon=lon, alt=alt,
                          ecef=np.asarray(lla_to_ecef(lat, lon, alt), float))


def fix_origin(ros: Any) -> tuple[float, float, float] | None:
    """A NavSatFix's position (rad, rad, m) when it has a fix, else None."""
    if int(ros.status.status) not in NAV_STATUS_FIX:
        return None
    return math.radians(float(ros.latitude)), math.radians(float(ros.longitude)), float(ros.altitude)


def optical_velocity(ros: Any, stamp: int, r: np.ndarray) -> m.OpticalVelocity:
    """geometry_msgs/TwistStamped -> the Correvit's velocity in its frame (the twist's axes turned by r); speed
    and slip angle from it."""
    v = r @ _vec(ros.twist.linear)
    vx, vy = float(v[0]), float(v[1])
    return m.OpticalVelocity(header=_header(stamp, "correvit"), vx=vx, vy=vy, speed=math.hypot(vx, vy),
                             angle=math.atan2(vy, vx))


def heading(ros: Any, stamp: int, default_std: float | None = None) -> m.Heading:
    """sensor_msgs/Imu with an orientation (a dual-antenna heading) -> Heading: the yaw in enu, its sigma from
    orientation_covariance[8] (else the map's std_deg)."""
    q = ros.orientation
    yaw = quaternion_yaw((float(q.x), float(q.y), float(q.z), float(q.w)))
    cov = np.asarray(ros.orientation_covariance, float)
    if cov.size == 9 and cov[0] >= 0.0 and math.isfinite(cov[8]) and cov[8] > 0.0:
        std = math.sqrt(float(cov[8]))
    elif default_std is not None:
        std = default_std
    else:
        raise ConvertError("heading Imu without a yaw variance (orientation_covariance[8]), and the map gives no "
                           "std_deg")
    if not math.isfinite(yaw):
        raise ConvertError("heading Imu with a non-finite orientation")
    return m.Heading(header=_header(stamp, "enu"), heading=yaw, std=std)


def _joint_values(ros: Any, joints: Sequence[str], field_name: str) -> list[float]:
    """The `field_name` values (position, velocity, effort) of the named joints of a sensor_msgs/JointState."""
    names = [str(n) for n in ros.name]
    values = np.asarray(getattr(ros, field_name), float)
    missing = [j for j in joints if j not in names]
    if missing:
        raise ConvertError(f"JointState without joint {missing[0]!r} (has {', '.join(names) or 'none'})")
    if len(values) != len(names):
        raise ConvertError(f"JointState with {len(names)} names and {len(values)} {field_name} values")
    out = [float(values[names.index(j)]) for j in joints]
    if not all(math.isfinite(v) for v in out):
        raise ConvertError(f"JointState with a non-finite {field_name}")
    return out


def wheel_speeds(ros: Any, stamp: int, joints: Sequence[str]) -> m.WheelSpeeds:
    """sensor_msgs/JointState -> WheelSpeeds: the velocities (rad/s) of the fl, fr, rl, rr joints."""
    return m.WheelSpeeds(header=_header(stamp, "body"), omega=np.array(_joint_values(ros, joints, "velocity")))


def steering_angle(ros: Any, stamp: int, joints: Sequence[str]) -> m.SteeringAngle:
    """sensor_msgs/JointState -> SteeringAngle: the position (rad, positive left) of the steering joint."""
    return m.SteeringAngle(header=_header(stamp, "body"), angle=_joint_values(ros, joints, "position")[0])


def brake_pressure(ros: Any, stamp: int, joints: Sequence[str]) -> m.BrakePressure:
    """sensor_msgs/JointState -> BrakePressure: the efforts (Pa) of the front and rear circuits' joints."""
    front, rear = _joint_values(ros, joints, "effort")
    return m.BrakePressure(header=_header(stamp, "body"), front=front, rear=rear)


def _cloud_dtype(ros: Any) -> np.dtype:
    names, formats, offsets = [], [], []
    for f in ros.fields:
        if int(f.datatype) not in POINT_FIELD_DTYPE:
            raise ConvertError(f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        names.append(str(f.name))
        base = "<" + POINT_FIELD_DTYPE[int(f.datatype)]
        formats.append(base if int(f.count) <= 1 else (base, (int(f.count),)))
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(ros.point_step)})


def _field(rec: np.ndarray, names: Sequence[str]) -> np.ndarray | None:
    present = rec.dtype.names or ()
    return next((rec[n] for n in names if n in present), None)


def _time_offsets(rec: np.ndarray, stamp_s: float) -> np.ndarray:
    """Per-point times after the cloud's stamp [ns]: integer fields are ns, float fields seconds; values that
    look absolute (beyond a day) are taken relative to the stamp."""
    t = _field(rec, TIME_FIELDS)
    if t is None:
        return np.zeros(len(rec), np.int64)
    if t.dtype.kind == "f":
        s = t.astype(np.float64)
        s = s - stamp_s if s.size and float(np.nanmax(np.abs(s))) > 86_400.0 else s
        return np.round(np.nan_to_num(s) * 1e9).astype(np.int64)
    ns = t.astype(np.int64)
    return ns - int(stamp_s * 1e9) if ns.size and int(np.max(np.abs(ns))) > 86_400 * 10**9 else ns


def point_cloud(ros: Any, stamp: int, r: np.ndarray, header_s: float) -> m.PointCloud:
    """sensor_msgs/PointCloud2 -> PointCloud in the LiDAR frame (the cloud's axes turned by r); points with a
    non-finite coordinate (an organised cloud's empty returns) are left out. header_s: the cloud's own header
    stamp [s], for absolute per-point times."""
    if ros.is_bigendian:
        raise ConvertError("big-endian PointCloud2 is not supported")
    dt = _cloud_dtype(ros)
    if not {"x", "y", "z"} <= set(dt.names or ()):
        raise ConvertError(f"PointCloud2 without x, y, z fields (has {', '.join(dt.names or ())})")
    h, w, step, row = int(ros.height), int(ros.width), int(ros.point_step), int(ros.row_step)
    data = np.asarray(ros.data, np.uint8)
    if h * w and (h - 1) * row + w * step > data.size:
        raise ConvertError(f"PointCloud2 data of {data.size} bytes is short of {h} x {w} points")
    rec = np.ndarray((h, w), dtype=dt, buffer=data.tobytes(), strides=(row, step)).reshape(-1) if h * w else \
        np.zeros(0, dt)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64) if len(rec) else np.zeros((0, 3))
    keep = np.isfinite(xyz).all(axis=1)
    intensity, ring = _field(rec, INTENSITY_FIELDS), _field(rec, RING_FIELDS)
    n = int(keep.sum())
    return m.PointCloud(
        header=_header(stamp, "lidar"), xyz=(xyz[keep] @ r.T).astype(np.float32),
        intensity=(intensity[keep].astype(np.float32) if intensity is not None else np.zeros(n, np.float32)),
        ring=(ring[keep].astype(np.uint16) if ring is not None else np.zeros(n, np.uint16)),
        time_offset_ns=_time_offsets(rec, header_s)[keep])


def ouster_packet(ros: Any, stamp: int, topic: str) -> m.RawPacket:
    """ouster_sensor_msgs/PacketMsg -> RawPacket: the UDP payload as the sensor sent it, received at `stamp`
    (the bag's time: the message has no header), for the lidar service to decode like a live packet."""
    data = bytes(np.asarray(ros.buf, np.uint8))
    if not data:
        raise ConvertError("empty Ouster packet")
    return m.RawPacket(header=_header(stamp, "raw"), source=f"ros2:{topic}"[:64], data=data, rx_time_ns=int(stamp))


def ouster_metadata(ros: Any, stamp: int, topic: str) -> m.SensorMetadata:
    """std_msgs/String holding the sensor's metadata JSON (ouster-ros's /ouster/metadata) -> SensorMetadata;
    whether its layout is one the lidar reads is the lidar's to say (services.lidar.ouster_meta)."""
    try:
        doc = json.loads(ros.data)
    except ValueError as e:
        raise ConvertError(f"Ouster metadata is not JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ConvertError("Ouster metadata is not a JSON object")
    return m.SensorMetadata(header=_header(stamp, "raw"), source=f"ros2:{topic}"[:64], json=ros.data)


def can_frame(ros: Any, stamp: int, bus: str) -> m.CanFrame | None:
    """can_msgs/Frame -> CanFrame on `bus` (received at `stamp`); error and remote frames carry no data: None."""
    if ros.is_error or ros.is_rtr:
        return None
    dlc = min(int(ros.dlc), 8)
    return m.CanFrame(header=_header(stamp, "can"), bus=bus, arbitration_id=int(ros.id),
                      is_extended=bool(ros.is_extended), is_fd=False, dlc=dlc,
                      data=bytes(np.asarray(ros.data, np.uint8)[:dlc]), rx_time_ns=int(stamp))


def truth_state(ros: Any, stamp: int) -> m.TruthState:
    """nav_msgs/Odometry (a reference: a simulator's truth, an RTK system's solution) -> TruthState: the planar
    pose, the body velocity (the twist in the child frame, as ROS has it), the yaw rate; the rest zero."""
    p, q = ros.pose.pose.position, ros.pose.pose.orientation
    yaw = quaternion_yaw((float(q.x), float(q.y), float(q.z), float(q.w)))
    vx, vy = float(ros.twist.twist.linear.x), float(ros.twist.twist.linear.y)
    slip = math.atan2(vy, vx) if math.hypot(vx, vy) > MIN_SPEED_SLIP else 0.0
    return m.TruthState(header=_header(stamp, "enu"), pose=np.array([float(p.x), float(p.y), yaw]),
                        vel=np.array([vx, vy]), yaw_rate=float(ros.twist.twist.angular.z), slip_angle=slip)
