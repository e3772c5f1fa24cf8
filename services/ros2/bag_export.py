"""`fsd export ros2 run.mcap -o BAG`: a recording as a ROS 2 bag (rosbags' writer, MCAP or sqlite3 storage,
CDR), that `ros2 bag play` reads.

Topics (services.ros2.topics names them after the keys):

| key | ROS 2 topic | type |
| --- | --- | --- |
| fsd/state | /fsd/state | nav_msgs/Odometry (enu -> body, with covariance) |
| fsd/truth/state | /fsd/truth/state | nav_msgs/Odometry (enu -> truth; the truth mapped into the estimator's enu) |
| fsd/perception/cones, fsd/slam/map, fsd/truth/cones | same | visualization_msgs/MarkerArray |
| fsd/sensor/lidar/points, fsd/perception/lidar/points | same | sensor_msgs/PointCloud2 |
| fsd/sensor/gnss/N, fsd/sensor/ins, fsd/ref/enu | /fsd/sensor/gnssN, ... | sensor_msgs/NavSatFix |
| fsd/sensor/imu, fsd/sensor/lidar/imu | same | sensor_msgs/Imu |
| fsd/sensor/correvit | same | geometry_msgs/TwistStamped |
| fsd/sensor/heading | same | sensor_msgs/Imu (frame enu; the orientation only: the yaw, its variance at [8]) |
| fsd/sensor/wheels, fsd/sensor/steering, fsd/sensor/brakes | same | sensor_msgs/JointState (wheel_fl..rr velocity
  rad/s; steering position rad; brake_front/rear effort Pa) |
| (every state, every truth state) | /tf | tf2_msgs/TFMessage |
| (the car config's mountings) | /tf_static | tf2_msgs/TFMessage, transient local |

Header stamps and bag times are the measurement times, as ROS time (Unix ns: GPS - 315964800 s + 18 leap s)
by default, or GPS ns as recorded (`--time gps`). Everything else (raw bytes, health, the filter snapshot) has
no standard ROS 2 type and is left out. The estimator's inputs are all there, lossless, so `fsd import ros2`
of the bag gives the estimator the same output as the recording (tests/ros2/test_round_trip.py).
"""

from __future__ import annotations

import os
import shutil
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer

from schemas import SchemaError, decode_as, keys
from schemas import messages as m
from schemas.codec import Message
from services.common.record import Record
from services.common.timebase import gps_to_unix_ns
from services.foxglove.geometry import body_height
from services.foxglove.inputs import ExportError, check_output, origins, recording_keys
from services.recorder.mcap_io import read_records
from services.ros2 import to_ros
from services.ros2 import types as t
from services.ros2.topics import ros_topic
from services.runtime.carconfig import CarConfig
from services.viewer.frames import TruthAlignment

BAG_VERSION = 8  # rosbag2 metadata of Jazzy (Humble's rosbag2 needs `ros2 bag reindex`: see the docs)
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
TIME_BASES = ("unix", "gps")
_ZERO = QosTime(0, 0)
LATCHED_QOS = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, _ZERO, _ZERO,
                  QosLiveliness.AUTOMATIC, _ZERO, False)
TF, TF_STATIC = "/tf", "/tf_static"
EXPORTED = (keys.STATE, keys.TRUTH_STATE, keys.TRUTH_CONES, keys.CONES, keys.SLAM_MAP, keys.LIDAR_POINTS,
            keys.LIDAR_OBSTACLES, keys.GNSS_FIX, keys.INS, keys.ENU_REF, keys.IMU, keys.LIDAR_IMU, keys.CORREVIT,
            keys.HEADING, keys.WHEELS, keys.STEERING, keys.BRAKES)


@dataclass
class BagResult:
    path: str
    storage: str
    records: int = 0
    skipped: int = 0  # keys without a ROS 2 type here
    rejected: int = 0  # payloads that did not decode
    per_topic: Counter = field(default_factory=Counter)

    def summary(self) -> dict:
        return {"output": self.path, "storage": self.storage, "records": self.records,
                "messages": sum(self.per_topic.values()), "topics": dict(sorted(self.per_topic.items())),
                "skipped": self.skipped, "rejected": self.rejected}


class _Converter:
    """Record -> [(topic, ROS type, message)], with what needs the whole recording (origins, the body height)."""

    def __init__(self, config: CarConfig, align: TruthAlignment | None, clock: Callable[[int], int]) -> None:
        self.height = body_height(config)
        self.mountings = tuple(config.mountings.values())
        self.align = align
        self.clock = clock
        self._truth_cones: bytes | None = None
        self._streams: dict[str, keys.Stream | None] = {}
        self._by_stream: dict[keys.Stream, Callable[[str, Any, int], list[tuple[str, str, Any]]]] = {
            keys.STATE: lambda k, s, ts: [(ros_topic(k), t.ODOMETRY, to_ros.state_odometry(s, ts)),
                                          (TF, t.TF, to_ros.car_tf(ts, "body", s.x[:3], self.height))],
            keys.TRUTH_STATE: self._truth,
            keys.TRUTH_CONES: self._truth_cones_markers,
            keys.CONES: lambda k, c, ts: [(ros_topic(k), t.MARKER_ARRAY, to_ros.cone_markers(
                ts, c.header.frame or c.FRAME, "cones", c.xy, c.colour, c.cov, -self.height))],
            keys.SLAM_MAP: lambda k, cm, ts: [(ros_topic(k), t.MARKER_ARRAY, to_ros.cone_markers(
                ts, "enu", "slam_map", cm.xy, cm.colour, cm.cov, 0.0))],
            keys.LIDAR_POINTS: self._points,
            keys.LIDAR_OBSTACLES: self._points,
            keys.GNSS_FIX: lambda k, g, ts: [(ros_topic(k), t.NAV_SAT_FIX, to_ros.gnss_fix(g, ts))],
            keys.INS: lambda k, s, ts: [(ros_topic(k), t.NAV_SAT_FIX, to_ros.ins_fix(s, ts))],
            keys.ENU_REF: lambda k, r, ts: [(ros_topic(k), t.NAV_SAT_FIX, to_ros.enu_origin(r, ts))],
            keys.IMU: lambda k, i, ts: [(ros_topic(k), t.IMU, to_ros.imu(i, ts))],
            keys.LIDAR_IMU: lambda k, i, ts: [(ros_topic(k), t.IMU, to_ros.imu(i, ts))],
            keys.CORREVIT: lambda k, c, ts: [(ros_topic(k), t.TWIST_STAMPED, to_ros.twist_stamped(c, ts))],
            keys.HEADING: lambda k, h, ts: [(ros_topic(k), t.IMU, to_ros.heading_imu(h, ts))],
            keys.WHEELS: lambda k, w, ts: [(ros_topic(k), t.JOINT_STATE, to_ros.wheel_joints(w, ts))],
            keys.STEERING: lambda k, st, ts: [(ros_topic(k), t.JOINT_STATE, to_ros.steering_joint(st, ts))],
            keys.BRAKES: lambda k, b, ts: [(ros_topic(k), t.JOINT_STATE, to_ros.brake_joints(b, ts))],
        }

    def stream(self, key: str) -> keys.Stream | None:
        if key not in self._streams:
            s = keys.stream_for(key)
            self._streams[key] = s if s in self._by_stream else None
        return self._streams[key]

    def static(self, stamp: int) -> tuple[str, str, Any]:
        return TF_STATIC, t.TF, to_ros.mounting_tf(self.clock(stamp), self.mountings)

    def convert(self, key: str, stream: keys.Stream, msg: Message) -> list[tuple[str, str, Any]]:
        return self._by_stream[stream](key, msg, self.clock(msg.header.stamp))

    def _points(self, key: str, pc: m.PointCloud, ts: int) -> list[tuple[str, str, Any]]:
        return [(ros_topic(key), t.POINT_CLOUD2, to_ros.point_cloud2(pc, ts))]

    def _truth(self, key: str, s: m.TruthState, ts: int) -> list[tuple[str, str, Any]]:
        pose = self.align.pose(s.pose) if self.align is not None else tuple(float(v) for v in s.pose)
        return [(ros_topic(key), t.ODOMETRY, to_ros.truth_odometry(s, pose, ts)),
                (TF, t.TF, to_ros.car_tf(ts, "truth", pose, self.height))]

    def _truth_cones_markers(self, key: str, cm: m.ConeMap, ts: int) -> list[tuple[str, str, Any]]:
        sig = cm.xy.tobytes() + cm.colour.tobytes()
        if sig == self._truth_cones:
            return []
        self._truth_cones = sig
        xy = self.align.xy(cm.xy) if self.align is not None else cm.xy
        return [(ros_topic(key), t.MARKER_ARRAY, to_ros.cone_markers(ts, "enu", "truth_cones", xy, cm.colour, None,
                                                                     0.0, alpha=0.5))]


def _prepare(out: str | os.PathLike, force: bool) -> Path:
    """A bag is a folder: an existing one is replaced only with force, and only when it is a bag."""
    path = Path(out)
    if path.exists() and force:
        if not (path / "metadata.yaml").is_file():
            raise ExportError(f"{path}: exists and is no ROS 2 bag (no metadata.yaml): not replaced")
        shutil.rmtree(path)
    return check_output(path, force=False)


def export_bag(records: Iterable[Record], out: str | os.PathLike, config: CarConfig,
               enu_ref: m.EnuReference | None = None, truth_origin: m.EnuReference | None = None,
               storage: str = "mcap", time_base: str = "unix", force: bool = False) -> BagResult:
    """Write records as a ROS 2 bag at out (a folder)."""
    if storage not in STORAGES:
        raise ExportError(f"storage {storage!r}: expected {' or '.join(STORAGES)}")
    if time_base not in TIME_BASES:
        raise ExportError(f"time base {time_base!r}: expected {' or '.join(TIME_BASES)}")
    path = _prepare(out, force)
    align = None
    if enu_ref is not None and truth_origin is not None:
        align = TruthAlignment((truth_origin.lat, truth_origin.lon, truth_origin.alt),
                               (enu_ref.lat, enu_ref.lon, enu_ref.alt))
    conv = _Converter(config, align, gps_to_unix_ns if time_base == "unix" else int)
    res = BagResult(str(path), storage)
    try:
        _write(records, path, storage, conv, res)
    except BaseException:
        shutil.rmtree(path, ignore_errors=True)  # no half bag left behind
        raise
    return res


def _write(records: Iterable[Record], path: Path, storage: str, conv: _Converter, res: BagResult) -> None:
    store = t.store()
    with Writer(path, version=BAG_VERSION, storage_plugin=STORAGES[storage]) as writer:
        conns: dict[str, Any] = {}

        def write(topic: str, msgtype: str, msg: Any, stamp: int) -> None:
            conn = conns.get(topic)
            if conn is None:
                qos = [LATCHED_QOS] if topic == TF_STATIC else []
                conn = conns[topic] = writer.add_connection(topic, msgtype, typestore=store, offered_qos_profiles=qos)
            writer.write(conn, stamp, store.serialize_cdr(msg, msgtype))
            res.per_topic[topic] += 1

        for rec in records:
            res.records += 1
            stream = conv.stream(rec.key)
            if stream is None:
                res.skipped += 1
                continue
            try:
                msg = decode_as(stream.type, rec.payload, rec.key)
            except SchemaError:
                res.rejected += 1
                continue
            if TF_STATIC not in conns:
                topic, msgtype, tf = conv.static(msg.header.stamp)
                write(topic, msgtype, tf, conv.clock(msg.header.stamp))
            for topic, msgtype, ros_msg in conv.convert(rec.key, stream, msg):
                write(topic, msgtype, ros_msg, conv.clock(msg.header.stamp))


def export_file(recording: str | os.PathLike, out: str | os.PathLike, config: CarConfig, storage: str = "mcap",
                time_base: str = "unix", force: bool = False) -> BagResult:
    """A recording file -> a ROS 2 bag; only the exported keys are read."""
    if not force:
        check_output(out, force=False)  # before any reading
    enu, truth = origins(recording)
    wanted = [k for k in recording_keys(recording) if any(s.matches(k) for s in EXPORTED)]
    records = read_records(recording, topics=wanted or [keys.STATE.key()])
    return export_bag(records, out, config, enu_ref=enu, truth_origin=truth, storage=storage, time_base=time_base,
                      force=force)
