"""`fsd export ros2`: real bags (MCAP and sqlite3 storage) read back with rosbags' own reader: topics, types,
counts, stamps and exact values."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from schemas import decode, keys
from services.cli.main import main
from services.common.timebase import gps_to_unix_ns
from services.foxglove import points, style
from services.foxglove.geometry import body_height
from services.ros2 import types as t
from services.ros2.bag_export import export_file


def _read(bag: Path) -> dict[str, list[tuple[int, str, object]]]:
    """topic -> [(bag time, type, message)]"""
    out: dict[str, list] = {}
    with AnyReader([bag]) as reader:
        for conn, stamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append((stamp, conn.msgtype, reader.deserialize(raw, conn.msgtype)))
    return out


@pytest.fixture(scope="module", params=["mcap", "sqlite3"])
def bag(request, drive_file, config, tmp_path_factory):
    out = tmp_path_factory.mktemp(request.param) / "bag"
    res = export_file(drive_file, out, config, storage=request.param)
    return res, _read(out)


def _decoded(drive, stream):
    return [decode(r.key, r.payload) for r in drive if stream.matches(r.key)]


def test_topics_types_counts(bag, drive):
    res, msgs = bag
    types = {topic: {m[1] for m in v} for topic, v in msgs.items()}
    assert types == {
        "/tf_static": {t.TF}, "/tf": {t.TF}, "/fsd/state": {t.ODOMETRY}, "/fsd/truth/state": {t.ODOMETRY},
        "/fsd/sensor/imu": {t.IMU}, "/fsd/sensor/gnss1": {t.NAV_SAT_FIX}, "/fsd/sensor/gnss2": {t.NAV_SAT_FIX},
        "/fsd/sensor/ins": {t.NAV_SAT_FIX}, "/fsd/ref/enu": {t.NAV_SAT_FIX}, "/fsd/sensor/correvit": {t.TWIST_STAMPED},
        "/fsd/perception/cones": {t.MARKER_ARRAY}, "/fsd/slam/map": {t.MARKER_ARRAY},
        "/fsd/truth/cones": {t.MARKER_ARRAY}, "/fsd/sensor/lidar/points": {t.POINT_CLOUD2},
        "/fsd/sensor/heading": {t.IMU}, "/fsd/sensor/wheels": {t.JOINT_STATE}, "/fsd/sensor/steering": {t.JOINT_STATE},
        "/fsd/sensor/brakes": {t.JOINT_STATE},
    }
    n = Counter(r.key for r in drive)
    assert len(msgs["/fsd/state"]) == n[keys.STATE.key()] > 300
    assert len(msgs["/fsd/sensor/imu"]) == n[keys.IMU.key()]
    assert len(msgs["/fsd/sensor/gnss1"]) == n[keys.GNSS_FIX.key(antenna=1)]
    assert len(msgs["/fsd/sensor/wheels"]) == n[keys.WHEELS.key()] > 50
    assert len(msgs["/tf"]) == n[keys.STATE.key()] + n[keys.TRUTH_STATE.key()]
    assert len(msgs["/tf_static"]) == 1
    assert sum(res.per_topic.values()) == sum(len(v) for v in msgs.values())


def test_stamps_are_ros_time(bag, drive):
    _, msgs = bag
    imus = _decoded(drive, keys.IMU)
    for (bag_t, _, ros), imu in zip(msgs["/fsd/sensor/imu"], imus, strict=True):
        assert bag_t == t.stamp_ns(ros.header) == gps_to_unix_ns(imu.header.stamp)
    imu, ros = imus[5], msgs["/fsd/sensor/imu"][5][2]
    assert ros.header.frame_id == "body" and ros.orientation_covariance[0] == -1.0
    assert [ros.linear_acceleration.x, ros.linear_acceleration.y, ros.linear_acceleration.z] == imu.accel.tolist()
    assert [ros.angular_velocity.x, ros.angular_velocity.y, ros.angular_velocity.z] == imu.gyro.tolist()


def test_odometry_with_covariance(bag, drive):
    _, msgs = bag
    s = _decoded(drive, keys.STATE)[-1]
    _, _, odo = msgs["/fsd/state"][-1]
    assert (odo.header.frame_id, odo.child_frame_id) == ("enu", "body")
    assert (odo.pose.pose.position.x, odo.pose.pose.position.y) == (s.x[0], s.x[1])
    q = odo.pose.pose.orientation
    assert math.isclose(2 * math.atan2(q.z, q.w), s.x[2])
    cov = odo.pose.covariance.reshape(6, 6)
    assert (cov[0, 0], cov[0, 1], cov[0, 5], cov[5, 5], cov[2, 2]) == (s.cov[0, 0], s.cov[0, 1], s.cov[0, 2],
                                                                     s.cov[2, 2], 0.0)
    tw = odo.twist
    assert (tw.twist.linear.x, tw.twist.linear.y, tw.twist.angular.z) == tuple(s.x[3:6])
    assert tw.covariance.reshape(6, 6)[5, 5] == s.cov[5, 5]


def test_fixes_twist_markers_cloud_tf(bag, drive, config):
    _, msgs = bag
    g = _decoded(drive, keys.GNSS_FIX)[0]
    fix = msgs[f"/fsd/sensor/gnss{g.antenna}"][0][2]
    assert fix.header.frame_id == f"gnss{g.antenna}" and fix.status.status == 0
    assert (fix.latitude, fix.longitude, fix.altitude) == (math.degrees(g.lat), math.degrees(g.lon), g.alt)
    n, e, d = g.pos_std
    assert fix.position_covariance.tolist() == [e * e, 0, 0, 0, n * n, 0, 0, 0, d * d]
    c = _decoded(drive, keys.CORREVIT)[0]
    tw = msgs["/fsd/sensor/correvit"][0][2]
    assert tw.header.frame_id == "correvit" and (tw.twist.linear.x, tw.twist.linear.y) == (c.vx, c.vy)
    (_, _, cones), = msgs["/fsd/perception/cones"]
    Marker = t.cls("visualization_msgs/msg/Marker")
    assert cones.markers[0].action == Marker.DELETEALL
    cyl = [mk for mk in cones.markers[1:] if mk.type == Marker.CYLINDER]
    assert [(mk.pose.position.x, mk.pose.position.y) for mk in cyl] == [(5.0, 1.5), (7.5, -1.5)]
    assert cyl[0].header.frame_id == "body" and cyl[0].scale.z == style.SMALL_CONE_M[1]
    assert cyl[0].pose.position.z == pytest.approx(-body_height(config) + style.SMALL_CONE_M[1] / 2)
    ellipses = [mk for mk in cones.markers if mk.ns == "cones/covariance"]
    assert len(ellipses) == 2 and ellipses[0].scale.x == pytest.approx(2 * 3 * 0.2)
    (_, _, cloud), = msgs["/fsd/sensor/lidar/points"]
    assert (cloud.height, cloud.width, cloud.point_step, cloud.header.frame_id) == (1, 3, 24, "lidar")
    assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("t_ns", 20, 5)]
    rec = np.frombuffer(cloud.data.tobytes(), points.POINT_DTYPE)
    np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], 1),
                                  _decoded(drive, keys.LIDAR_POINTS)[0].xyz)
    (_, _, static), = msgs["/tf_static"]
    by_child = {tr.child_frame_id: tr for tr in static.transforms}
    assert set(by_child) == set(config.mountings) and by_child["lidar"].header.frame_id == "body"
    assert by_child["gnss1"].transform.translation.x == config.mounting("gnss1").xyz[0]


def test_cli_gps_time_and_refusals(drive_file, drive, tmp_path, capsys):
    out = tmp_path / "bag"
    assert main(["export", "ros2", drive_file, "-o", str(out), "--time", "gps", "--storage", "sqlite3"]) == 0
    assert (out / "metadata.yaml").is_file()
    msgs = _read(out)
    assert msgs["/fsd/sensor/imu"][0][0] == _decoded(drive, keys.IMU)[0].header.stamp
    assert main(["export", "ros2", drive_file, "-o", str(out)]) == 2
    assert "exists (use --force to overwrite)" in capsys.readouterr().err
    assert main(["export", "ros2", drive_file, "-o", str(out), "--force"]) == 0  # a bag: replaced
    folder = tmp_path / "notabag"
    folder.mkdir()
    assert main(["export", "ros2", drive_file, "-o", str(folder), "--force"]) == 2
    assert "is no ROS 2 bag" in capsys.readouterr().err and folder.is_dir()
