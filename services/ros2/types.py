"""The ROS 2 message types both directions use: ROS 2 Jazzy's standard definitions (rosbags' type store) plus
can_msgs/msg/Frame (ros2_socketcan's and ros_canopen's CAN frame) and ouster_sensor_msgs/msg/PacketMsg
(ouster-ros's raw lidar and IMU packets), which no standard store has."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

STORE = Stores.ROS2_JAZZY
CAN_FRAME = "can_msgs/msg/Frame"
CAN_FRAME_MSG = """\
std_msgs/Header header
uint32 id
bool is_rtr
bool is_extended
bool is_error
uint8 dlc
uint8[8] data
"""

OUSTER_PACKET = "ouster_sensor_msgs/msg/PacketMsg"  # ouster-ros: /ouster/lidar_packets, /ouster/imu_packets
OUSTER_PACKET_MSG = "uint8[] buf\n"
STRING = "std_msgs/msg/String"  # ouster-ros: /ouster/metadata (the sensor's metadata JSON, latched)

IMU = "sensor_msgs/msg/Imu"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
TF = "tf2_msgs/msg/TFMessage"


@functools.cache
def store() -> Typestore:
    ts = get_typestore(STORE)
    ts.register(get_types_from_msg(CAN_FRAME_MSG, CAN_FRAME))
    ts.register(get_types_from_msg(OUSTER_PACKET_MSG, OUSTER_PACKET))
    return ts


def cls(name: str) -> Any:
    """The message class of a type name, e.g. cls(IMU)(header=..., ...)."""
    return store().types[name]


_NUMPY = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
          "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64,
          "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


def _default(node: tuple) -> Any:
    kind, sub = node
    if kind == Nodetype.BASE:
        base = sub[0]
        return "" if base in ("string", "wstring") else False if base == "bool" else 0.0 if "float" in base else 0
    if kind == Nodetype.NAME:
        return new(sub)
    (item_kind, item), size = sub
    if item_kind == Nodetype.BASE and item[0] in _NUMPY:
        return np.zeros(size if kind == Nodetype.ARRAY else 0, _NUMPY[item[0]])
    return [_default((item_kind, item)) for _ in range(size if kind == Nodetype.ARRAY else 0)]


def new(msgtype: str, /, **fields: Any) -> Any:
    """A message of type `msgtype` with the given fields and every other field at its default (zero, empty)."""
    defs = store().fielddefs[msgtype][1]
    values = {f: fields.pop(f) if f in fields else _default(node) for f, node in defs}
    if fields:
        raise TypeError(f"{msgtype} has no field(s) {sorted(fields)}")
    return cls(msgtype)(**values)


def stamp(ns: int) -> Any:
    """builtin_interfaces/msg/Time of a stamp in ns."""
    return cls("builtin_interfaces/msg/Time")(sec=int(ns) // 1_000_000_000, nanosec=int(ns) % 1_000_000_000)


def header(ns: int, frame: str) -> Any:
    return new("std_msgs/msg/Header", stamp=stamp(ns), frame_id=frame)


def stamp_ns(header_msg: Any) -> int:
    """A message header's stamp in ns."""
    return int(header_msg.stamp.sec) * 1_000_000_000 + int(header_msg.stamp.nanosec)
