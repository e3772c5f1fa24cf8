"""Schema messages -> ROS 2 messages: one pure function per type (rosbags message objects; no I/O, no state).

Each function takes the stamp to write (the caller's choice of time base: ROS time, i.e. Unix, by default in
`fsd export ros2`). Frames keep the schema's names (`enu`, `body`, `imu`, `gnss1`, `gnss2`, `correvit`,
`lidar`, `truth`); as in the Foxglove export the scene is planar, enu's z = 0 being the road.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from schemas import messages as m
from schemas.enums import GnssFixType
from services.foxglove import geometry, points, style
from services.ros2 import types as t
from services.runtime.carconfig import Mounting

# NavSatStatus.status and NavSatFix.position_covariance_type codes
STATUS_NO_FIX, STATUS_FIX, STATUS_SBAS_FIX, STATUS_GBAS_FIX = -1, 0, 1, 2
SERVICE_GPS = 1
COVARIANCE_UNKNOWN, COVARIANCE_DIAGONAL_KNOWN = 0, 2
FIX_STATUS = {GnssFixType.NONE: STATUS_NO_FIX, GnssFixType.TIME_ONLY: STATUS_NO_FIX, GnssFixType.FIX_2D: STATUS_FIX,
              GnssFixType.FIX_3D: STATUS_FIX, GnssFixType.SBAS: STATUS_SBAS_FIX,
              GnssFixType.RTK_FLOAT: STATUS_GBAS_FIX, GnssFixType.RTK_FIXED: STATUS_GBAS_FIX}
# PointField datatypes of the numpy types points.POINT_FIELDS uses
POINT_FIELD_TYPE = {"<f4": 7, "<u2": 4, "<i4": 5}
PLANAR = (0, 1, 5)  # x, y and the rotation about z in a 6x6 pose or twist covariance


def _vector(x: float = 0.0, y: float = 0.0, z: float = 0.0, name: str = "geometry_msgs/msg/Vector3") -> Any:
    return t.new(name, x=float(x), y=float(y), z=float(z))


def _quaternion(q: geometry.Quaternion) -> Any:
    return t.new("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3])


def _planar_pose(x: float, y: float, yaw: float, z: float = 0.0) -> Any:
    return t.new("geometry_msgs/msg/Pose", position=_vector(x, y, z, "geometry_msgs/msg/Point"),
                 orientation=_quaternion(geometry.yaw_quaternion(float(yaw))))


def planar_covariance(cov3: np.ndarray | None) -> np.ndarray:
    """A 3x3 covariance of (x, y, yaw) or (v_x, v_y, r) -> the 6x6 row-major of ROS (z, roll, pitch: 0)."""
    out = np.zeros((6, 6))
    if cov3 is not None:
        out[np.ix_(PLANAR, PLANAR)] = np.asarray(cov3, float)
    return out.reshape(36)


def odometry(stamp: int, child: str, pose: Sequence[float], twist: Sequence[float],
             pose_cov: np.ndarray | None = None, twist_cov: np.ndarray | None = None) -> Any:
    """nav_msgs/Odometry: the pose in enu, the twist (v_x, v_y, r) in the child frame, as ROS has it."""
    return t.new(t.ODOMETRY, header=t.header(stamp, "enu"), child_frame_id=child,
                 pose=t.new("geometry_msgs/msg/PoseWithCovariance", pose=_planar_pose(*pose[:3]),
                            covariance=planar_covariance(pose_cov)),
                 twist=t.new("geometry_msgs/msg/TwistWithCovariance",
                             twist=t.new("geometry_msgs/msg/Twist", linear=_vector(twist[0], twist[1]),
                                         angular=_vector(0.0, 0.0, twist[2])),
                             covariance=planar_covariance(twist_cov)))


def state_odometry(s: m.VehicleState, stamp: int) -> Any:
    return odometry(stamp, "body", s.x[:3], s.x[3:6], s.cov[:3, :3], s.cov[3:6, 3:6])


def truth_odometry(s: m.TruthState, pose: Sequence[float], stamp: int) -> Any:
    """The true pose (mapped into the estimator's enu by the caller) and velocities; no covariance."""
    return odometry(stamp, "truth", pose, (float(s.vel[0]), float(s.vel[1]), float(s.yaw_rate)))


def imu(msg: m.Imu, stamp: int) -> Any:
    """sensor_msgs/Imu in the message's frame (the schema's: body axes); no orientation (covariance[0] = -1);
    unknown covariances are zero, as ROS has it."""
    orientation_cov = np.zeros(9)
    orientation_cov[0] = -1.0
    return t.new(t.IMU, header=t.header(stamp, msg.header.frame or msg.FRAME),
                 orientation=_quaternion((0.0, 0.0, 0.0, 1.0)), orientation_covariance=orientation_cov,
                 angular_velocity=_vector(*msg.gyro), linear_acceleration=_vector(*msg.accel))


def heading_imu(h: m.Heading, stamp: int) -> Any:
    """The dual-antenna heading as a sensor_msgs/Imu in frame enu carrying an orientation only: the yaw
    quaternion, its variance at [8] (roll and pitch are not measured: 0, unknown); angular velocity and linear
    acceleration not provided (their covariance[0] = -1, as ROS marks it)."""
    orientation_cov = np.zeros(9)
    orientation_cov[8] = float(h.std) ** 2
    absent = np.zeros(9)
    absent[0] = -1.0
    return t.new(t.IMU, header=t.header(stamp, h.header.frame or h.FRAME),
                 orientation=_quaternion(geometry.yaw_quaternion(float(h.heading))),
                 orientation_covariance=orientation_cov, angular_velocity_covariance=absent,
                 linear_acceleration_covariance=absent.copy())


WHEEL_JOINTS = ("wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
STEERING_JOINT = "steering"
BRAKE_JOINTS = ("brake_front", "brake_rear")


def _joints(stamp: int, frame: str, names: Sequence[str], position: Sequence[float] = (),
            velocity: Sequence[float] = (), effort: Sequence[float] = ()) -> Any:
    return t.new(t.JOINT_STATE, header=t.header(stamp, frame), name=list(names),
                 position=np.asarray(position, float), velocity=np.asarray(velocity, float),
                 effort=np.asarray(effort, float))


def wheel_joints(w: m.WheelSpeeds, stamp: int) -> Any:
    """sensor_msgs/JointState: the four wheels' angular speeds (rad/s) as velocities of WHEEL_JOINTS."""
    return _joints(stamp, w.header.frame or w.FRAME, WHEEL_JOINTS, velocity=w.omega)


def steering_joint(s: m.SteeringAngle, stamp: int) -> Any:
    """sensor_msgs/JointState: the road-wheel steering angle (rad, positive left) as the position of `steering`."""
    return _joints(stamp, s.header.frame or s.FRAME, (STEERING_JOINT,), position=(s.angle,))


def brake_joints(b: m.BrakePressure, stamp: int) -> Any:
    """sensor_msgs/JointState: the two circuits' pressures (Pa) as the efforts of BRAKE_JOINTS."""
    return _joints(stamp, b.header.frame or b.FRAME, BRAKE_JOINTS, effort=(b.front, b.rear))


def enu_covariance(std_ned: Sequence[float]) -> np.ndarray:
    """1-sigma north, east, down -> NavSatFix's covariance (east, north, up; row-major)."""
    n, e, d = (float(v) for v in std_ned)
    return np.diag([e * e, n * n, d * d]).reshape(9)


def nav_sat_fix(stamp: int, frame: str, lat: float, lon: float, alt: float, status: int,
                std_ned: Sequence[float] | None) -> Any:
    known = std_ned is not None and all(math.isfinite(v) for v in std_ned)
    return t.new(t.NAV_SAT_FIX, header=t.header(stamp, frame),
                 status=t.new("sensor_msgs/msg/NavSatStatus", status=status, service=SERVICE_GPS),
                 latitude=math.degrees(lat), longitude=math.degrees(lon), altitude=float(alt),
                 position_covariance=enu_covariance(std_ned) if known else np.zeros(9),  # type: ignore[arg-type]
                 position_covariance_type=COVARIANCE_DIAGONAL_KNOWN if known else COVARIANCE_UNKNOWN)


def gnss_fix(g: m.GnssFix, stamp: int) -> Any:
    """One antenna's fix in its frame (gnss1, gnss2); velocity, satellites and the fix type beyond NavSatStatus's
    four are not carried."""
    return nav_sat_fix(stamp, f"gnss{g.antenna}", g.lat, g.lon, g.alt, FIX_STATUS.get(g.fix, STATUS_FIX), g.pos_std)


def ins_fix(s: m.InsSolution, stamp: int) -> Any:
    u = float(s.pos_u)
    return nav_sat_fix(stamp, "imu", s.lat, s.lon, s.alt, STATUS_FIX, (u, u, u) if math.isfinite(u) else None)


def enu_origin(ref: m.EnuReference, stamp: int) -> Any:
    """The ENU origin (p_ref) as a NavSatFix in frame enu, so that an import finds the same origin."""
    return nav_sat_fix(stamp, "enu", ref.lat, ref.lon, ref.alt, STATUS_FIX, None)


def twist_stamped(c: m.OpticalVelocity, stamp: int) -> Any:
    """The Correvit's velocity over ground in its frame (speed and slip angle follow from it)."""
    return t.new(t.TWIST_STAMPED, header=t.header(stamp, c.header.frame or c.FRAME),
                 twist=t.new("geometry_msgs/msg/Twist", linear=_vector(c.vx, c.vy), angular=_vector()))


def point_cloud2(pc: m.PointCloud, stamp: int) -> Any:
    """An unorganised cloud (height 1) of points.POINT_DTYPE records: x, y, z, intensity, ring, t_ns."""
    fields = [t.new("sensor_msgs/msg/PointField", name=n, offset=o, datatype=POINT_FIELD_TYPE[ty], count=1)
              for n, o, ty in points.POINT_FIELDS]
    data = np.frombuffer(points.packed_points(pc), np.uint8)
    step = points.POINT_DTYPE.itemsize
    return t.new(t.POINT_CLOUD2, header=t.header(stamp, pc.header.frame or pc.FRAME), height=1, width=len(pc.xyz),
                 fields=fields, is_bigendian=False, point_step=step, row_step=step * len(pc.xyz), data=data,
                 is_dense=True)


def _color(rgba: Sequence[float]) -> Any:
    r, g, b, a = (float(c) for c in rgba)
    return t.new("std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=a)


def _marker(stamp: int, frame: str, ns: str, i: int, kind: int, pose: Any, scale: Sequence[float],
            rgba: Sequence[float]) -> Any:
    return t.new("visualization_msgs/msg/Marker", header=t.header(stamp, frame), ns=ns, id=i, type=kind, action=0,
                 pose=pose, scale=_vector(*scale), color=_color(rgba))


def cone_markers(stamp: int, frame: str, ns: str, xy: np.ndarray, colour: np.ndarray, cov: np.ndarray | None,
                 ground_z: float, alpha: float = 1.0) -> Any:
    """visualization_msgs/MarkerArray: a DELETEALL (the previous set goes), then a cylinder per cone in its
    colour and a flat sphere per covariance ellipse (namespace `<ns>/covariance`)."""
    Marker = t.cls("visualization_msgs/msg/Marker")
    out = [t.new("visualization_msgs/msg/Marker", header=t.header(stamp, frame), ns=ns,
                 action=Marker.DELETEALL, pose=_planar_pose(0.0, 0.0, 0.0))]
    for i in range(len(xy)):
        x, y, c = float(xy[i, 0]), float(xy[i, 1]), int(colour[i])
        d, h = style.cone_size(c)
        rgba = style.cone_rgba(c)
        out.append(_marker(stamp, frame, ns, i, Marker.CYLINDER, _planar_pose(x, y, 0.0, ground_z + 0.5 * h),
                           (d, d, h), (*rgba[:3], alpha)))
        if cov is not None:
            major, minor, yaw = geometry.ellipse(cov[i], style.N_SIGMA)
            if major > 0.0:
                out.append(_marker(stamp, frame, f"{ns}/covariance", i, Marker.SPHERE,
                                   _planar_pose(x, y, yaw, ground_z + 0.01), (major, max(minor, 1e-4), 0.02),
                                   style.translucent(rgba)))
    return t.new(t.MARKER_ARRAY, markers=out)


def _transform(stamp: int, parent: str, child: str, xyz: Sequence[float], q: geometry.Quaternion) -> Any:
    return t.new("geometry_msgs/msg/TransformStamped", header=t.header(stamp, parent), child_frame_id=child,
                 transform=t.new("geometry_msgs/msg/Transform", translation=_vector(*xyz), rotation=_quaternion(q)))


def car_tf(stamp: int, child: str, pose: Sequence[float], height: float) -> Any:
    """tf2_msgs/TFMessage: enu -> a car frame at a planar pose, its origin `height` above the road."""
    q = geometry.yaw_quaternion(float(pose[2]))
    return t.new(t.TF, transforms=[_transform(stamp, "enu", child, (pose[0], pose[1], height), q)])


def mounting_tf(stamp: int, mountings: Iterable[Mounting]) -> Any:
    """tf2_msgs/TFMessage for /tf_static: body -> each sensor frame (the car config's mountings)."""
    return t.new(t.TF, transforms=[_transform(stamp, "body", mt.name, mt.xyz, geometry.matrix_quaternion(mt.rotation))
                                   for mt in mountings])
