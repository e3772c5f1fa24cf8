"""The map file of `fsd import ros2`: which bag topic is which sensor (TOML).

    time = "unix"                   # the bag's header stamps: "unix" (ROS time, the default) or "gps"

    [origin]                        # optional: the ENU origin (default: the first message of a topic of sensor
    lla_deg = [49.33, 8.57, 96.0]   # "enu_ref", else the first fix of gnss1, as the ins takes it)

    [topics."/imu/data"]
    sensor = "imu"                  # imu | gnss1 | gnss2 | enu_ref | heading | correvit | wheels | steering
                                    # | brakes | lidar | ouster_lidar | ouster_imu | ouster_metadata | can
                                    # | truth
    rpy_deg = [0.0, 0.0, 0.0]       # optional: the message frame's axes in the schema frame (imu: body,
                                    # correvit: the Correvit's, lidar: the LiDAR's); roll, pitch, yaw
    [topics."/gps/fix"]
    sensor = "gnss1"
    pos_std_m = [2.5, 2.5, 5.0]     # optional: north, east, down 1-sigma for fixes without a covariance

    [topics."/heading"]             # a sensor_msgs/Imu whose orientation is the dual-antenna heading
    sensor = "heading"
    std_deg = 0.2                   # optional: for messages without a yaw variance

    [topics."/wheels"]              # sensor_msgs/JointState
    sensor = "wheels"               # velocities (rad/s); steering: position (rad); brakes: effort (Pa)
    joints = ["fl", "fr", "rl", "rr"]   # optional: the joint names (default: the export's, wheel_fl ...)

    [topics."/ouster/lidar_packets"]  # ouster-ros's raw packets (ouster_sensor_msgs/PacketMsg) and its
    sensor = "ouster_lidar"           # metadata (std_msgs/String): the lidar service decodes them as it
    [topics."/ouster/imu_packets"]    # does the sensor's UDP packets (stamped with the bag's receive time:
    sensor = "ouster_imu"             # PacketMsg has no header)
    [topics."/ouster/metadata"]
    sensor = "ouster_metadata"

    [topics."/can0/rx"]
    sensor = "can"
    bus = "vehicle"                 # the gateway's bus name ([interfaces.can.<bus>] of the car config)

    [mounting.gnss1]                # optional: the recording car's mountings, as in the car config
    cad_xyz = [1.6, 0.0, 0.95]      # (CAD frame); `fsd eval` / `fsd process` take them as config overrides
    cad_rpy_deg = [0.0, 0.0, 0.0]

Every problem is a MapError (one line, exit 2) naming the file and the key.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from schemas import keys
from services.common.errors import InputError
from services.ros2 import to_ros
from services.ros2 import types as t
from services.runtime import carconfig

# sensor -> (the ROS 2 types it takes, the key it becomes; {bus} filled from the entry)
SENSORS: dict[str, tuple[tuple[str, ...], str]] = {
    "imu": ((t.IMU,), keys.IMU.key()),
    "gnss1": ((t.NAV_SAT_FIX,), keys.GNSS_FIX.key(antenna=1)),
    "gnss2": ((t.NAV_SAT_FIX,), keys.GNSS_FIX.key(antenna=2)),
    "enu_ref": ((t.NAV_SAT_FIX,), keys.ENU_REF.key()),
    "heading": ((t.IMU,), keys.HEADING.key()),
    "correvit": ((t.TWIST_STAMPED,), keys.CORREVIT.key()),
    "wheels": ((t.JOINT_STATE,), keys.WHEELS.key()),
    "steering": ((t.JOINT_STATE,), keys.STEERING.key()),
    "brakes": ((t.JOINT_STATE,), keys.BRAKES.key()),
    "lidar": ((t.POINT_CLOUD2,), keys.LIDAR_POINTS.key()),
    "ouster_lidar": ((t.OUSTER_PACKET,), keys.RAW_OUSTER_LIDAR.key()),
    "ouster_imu": ((t.OUSTER_PACKET,), keys.RAW_OUSTER_IMU.key()),
    "ouster_metadata": ((t.STRING,), keys.RAW_OUSTER_META.key()),
    "can": ((t.CAN_FRAME,), keys.RAW_CAN.template),
    "truth": ((t.ODOMETRY,), keys.TRUTH_STATE.key()),
}
ROTATED = ("imu", "correvit", "lidar")  # the sensors whose values turn with rpy_deg
TIME_BASES = ("unix", "gps")
_TOPIC_KEYS = {"sensor", "rpy_deg", "pos_std_m", "bus", "std_deg", "joints"}
# the JointState sensors: their joints' default names (the export's) and the field read
JOINTS: dict[str, tuple[str, ...]] = {"wheels": to_ros.WHEEL_JOINTS, "steering": (to_ros.STEERING_JOINT,),
                                      "brakes": to_ros.BRAKE_JOINTS}


class MapError(InputError):
    pass


@dataclass(frozen=True)
class TopicMap:
    topic: str
    sensor: str
    key: str
    rotation: np.ndarray  # message frame axes -> schema frame axes
    pos_std: tuple[float, float, float] | None = None
    bus: str | None = None
    std: float | None = None  # heading: rad, for messages without a variance
    joints: tuple[str, ...] = ()  # wheels, steering, brakes

    @property
    def types(self) -> tuple[str, ...]:
        return SENSORS[self.sensor][0]


@dataclass(frozen=True)
class MapFile:
    path: str
    time_base: str
    topics: dict[str, TopicMap]
    origin_lla: tuple[float, float, float] | None  # rad, rad, m
    overrides: dict[str, Any]  # car-config overrides of the mountings

    def sensor_topics(self, sensor: str) -> list[TopicMap]:
        return [tm for tm in self.topics.values() if tm.sensor == sensor]


def _numbers(where: str, v: Any, n: int) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        raise MapError(f"{where}: expected {n} numbers")
    return tuple(float(x) for x in v)


def _topic(where: str, topic: str, entry: Any) -> TopicMap:
    if not isinstance(entry, dict):
        raise MapError(f"{where}: expected a table")
    unknown = sorted(set(entry) - _TOPIC_KEYS)
    if unknown:
        raise MapError(f"{where}.{unknown[0]}: unknown key (expected {', '.join(sorted(_TOPIC_KEYS))})")
    sensor = entry.get("sensor")
    if sensor not in SENSORS:
        raise MapError(f"{where}.sensor: {sensor!r} is no sensor this import knows ({', '.join(SENSORS)})")
    rot = np.eye(3)
    if "rpy_deg" in entry:
        if sensor not in ROTATED:
            raise MapError(f"{where}.rpy_deg: only for {', '.join(ROTATED)}")
        rot = carconfig.rpy_matrix(*np.radians(_numbers(f"{where}.rpy_deg", entry["rpy_deg"], 3)))
    std = None
    if "pos_std_m" in entry:
        if sensor not in ("gnss1", "gnss2"):
            raise MapError(f"{where}.pos_std_m: only for gnss1, gnss2")
        std = _numbers(f"{where}.pos_std_m", entry["pos_std_m"], 3)
        if min(std) <= 0.0:
            raise MapError(f"{where}.pos_std_m: must be positive")
    heading_std = None
    if "std_deg" in entry:
        if sensor != "heading":
            raise MapError(f"{where}.std_deg: only for heading")
        (deg,) = _numbers(f"{where}.std_deg", [entry["std_deg"]], 1)
        if deg <= 0.0:
            raise MapError(f"{where}.std_deg: must be positive")
        heading_std = math.radians(deg)
    joints = JOINTS.get(sensor, ())
    if "joints" in entry:
        v = entry["joints"]
        if sensor not in JOINTS:
            raise MapError(f"{where}.joints: only for {', '.join(JOINTS)}")
        if not isinstance(v, list) or len(v) != len(joints) or not all(isinstance(x, str) and x for x in v):
            raise MapError(f"{where}.joints: expected {len(joints)} joint names")
        joints = tuple(v)
    key, bus = SENSORS[sensor][1], None
    if sensor == "can":
        bus = entry.get("bus")
        if not isinstance(bus, str) or not bus:
            raise MapError(f"{where}.bus: a CAN topic needs its bus name")
        key = keys.RAW_CAN.key(bus=bus)
    elif "bus" in entry:
        raise MapError(f"{where}.bus: only for can")
    return TopicMap(topic, sensor, key, rot, std, bus, heading_std, joints)  # type: ignore[arg-type]


def _overrides(name: str, mounting: Any) -> dict[str, Any]:
    """The mountings as dotted car-config overrides, checked by loading the car config with them."""
    if not isinstance(mounting, dict):
        raise MapError(f"{name}: mounting: expected a table of mountings")
    out: dict[str, Any] = {}
    for sensor, table in mounting.items():
        if sensor not in carconfig.MOUNTINGS or not isinstance(table, dict):
            raise MapError(f"{name}: mounting.{sensor}: expected one of {', '.join(carconfig.MOUNTINGS)} as a table")
        for k, v in table.items():
            if k not in ("cad_xyz", "cad_rpy_deg"):
                raise MapError(f"{name}: mounting.{sensor}.{k}: unknown key (cad_xyz, cad_rpy_deg)")
            out[f"mounting.{sensor}.{k}"] = v
    try:
        carconfig.load(overrides=out)
    except carconfig.ConfigError as e:
        raise MapError(f"{name}: {e}") from None
    return out


def load(path: str | os.PathLike) -> MapFile:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise MapError(f"{p}: no such map file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise MapError(f"{p}: cannot be read ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise MapError(f"{p}: not TOML ({e})") from None
    unknown = sorted(set(data) - {"time", "origin", "topics", "mounting"})
    if unknown:
        raise MapError(f"{p}: {unknown[0]}: unknown key (expected time, origin, topics, mounting)")
    time_base = data.get("time", "unix")
    if time_base not in TIME_BASES:
        raise MapError(f"{p}: time: expected unix or gps, got {time_base!r}")
    topics = data.get("topics")
    if not isinstance(topics, dict) or not topics:
        raise MapError(f"{p}: topics: expected at least one [topics.\"/name\"] table")
    tmap = {name: _topic(f"{p}: topics.{name}", name, entry) for name, entry in topics.items()}
    for sensor in SENSORS:
        named = [tm.topic for tm in tmap.values() if tm.sensor == sensor]
        if len(named) > 1 and sensor != "can":
            raise MapError(f"{p}: topics {', '.join(named)} are all sensor {sensor}: one topic per sensor")
    origin = None
    if "origin" in data:
        o = data["origin"]
        if not isinstance(o, dict) or set(o) != {"lla_deg"}:
            raise MapError(f"{p}: origin: expected a table with lla_deg = [lat, lon, alt]")
        lat, lon, alt = _numbers(f"{p}: origin.lla_deg", o["lla_deg"], 3)
        if abs(lat) > 90.0 or abs(lon) > 180.0:
            raise MapError(f"{p}: origin.lla_deg: latitude or longitude out of range")
        origin = (math.radians(lat), math.radians(lon), alt)
    return MapFile(str(p), time_base, tmap, origin, _overrides(str(p), data.get("mounting", {})))
