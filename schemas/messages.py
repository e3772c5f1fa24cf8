"""Every message type of the system, defined once.

Units are SI, angles radians, times int ns on the global time base. ``FRAME`` is the default coordinate frame
(DESIGN.md: ``enu``, ``body``, sensor frames). Field docs say unit and frame where it is not obvious.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.codec import Message
from schemas.enums import GnssFixType
from schemas.fields import array, boolean, counters, enum, f64, field, integer, raw, text

U8, U16, U32 = 2**8 - 1, 2**16 - 1, 2**32 - 1


# --- raw bytes as the drivers read them (fsd/raw/...) ---------------------------------------------------------


@dataclass(slots=True)
class CanFrame(Message):
    """One CAN frame as received. stamp: receive time mapped onto the global base; rx_time_ns: raw host clock."""

    FRAME = "can"
    bus: str = field(text(32), "logical bus name, e.g. vehicle or sensors")
    arbitration_id: int = field(integer(0, 2**29 - 1))
    is_extended: bool = field(boolean())
    is_fd: bool = field(boolean())
    dlc: int = field(integer(0, 64))
    data: bytes = field(raw(64))
    rx_time_ns: int = field(integer(0), "receive time on the receiving host's clock")


@dataclass(slots=True)
class RawPacket(Message):
    """Bytes read from a device (VN-300 serial/UDP chunk, Ouster lidar or IMU UDP packet)."""

    FRAME = "raw"
    source: str = field(text(64), "device and port, e.g. vn300:/dev/pts/3 or ouster:7502")
    data: bytes = field(raw())
    rx_time_ns: int = field(integer(0), "receive time on the receiving host's clock")


@dataclass(slots=True)
class SensorMetadata(Message):
    """A device's self-description (the Ouster metadata JSON), published latched by its driver."""

    FRAME = "raw"
    source: str = field(text(64))
    json: str = field(text(1 << 20))


# --- decoded sensor samples --------------------------------------------------------------------------------------


@dataclass(slots=True)
class WheelSpeeds(Message):
    FRAME = "body"
    omega: np.ndarray = field(array("<f8", (4,)), "wheel angular speeds fl, fr, rl, rr [rad/s]")


@dataclass(slots=True)
class SteeringAngle(Message):
    FRAME = "body"
    angle: float = field(f64(), "road-wheel steering angle, positive left [rad]")


@dataclass(slots=True)
class BrakePressure(Message):
    FRAME = "body"
    front: float = field(f64(), "front circuit [Pa]")
    rear: float = field(f64(), "rear circuit [Pa]")


@dataclass(slots=True)
class OpticalVelocity(Message):
    """Kistler Correvit: velocity over ground at its mounting point, in its own frame."""

    FRAME = "correvit"
    vx: float = field(f64(), "[m/s]")
    vy: float = field(f64(), "[m/s]")
    speed: float = field(f64(), "|v| [m/s]")
    angle: float = field(f64(), "slip angle atan2(vy, vx) [rad]")


@dataclass(slots=True)
class GnssTime(Message):
    """The GPS time of a PPS edge (stamp = that edge on the global base) and where it came from."""

    FRAME = "time"
    week: int = field(integer(0, U16))
    tow_ns: int = field(integer(0, 604_800 * 10**9 - 1))
    leap_s: int = field(integer(-128, 127))
    source: str = field(text(32), "can or vn300")


@dataclass(slots=True)
class GnssFix(Message):
    """Raw position fix of one GNSS antenna. enu is relative to the shared EnuReference."""

    FRAME = "enu"
    antenna: int = field(integer(1, 3))
    lat: float = field(f64(), "[rad] WGS-84")
    lon: float = field(f64(), "[rad]")
    alt: float = field(f64(), "ellipsoidal height [m]")
    enu: np.ndarray = field(array("<f8", (3,), nan_ok=True), "antenna position in enu [m]; NaN before p_ref")
    pos_std: np.ndarray = field(array("<f8", (3,)), "1-sigma north, east, down [m]")
    vel_ned: np.ndarray = field(array("<f8", (3,), nan_ok=True), "[m/s]")
    fix: GnssFixType = field(enum(GnssFixType))
    num_sats: int = field(integer(0, U8))


@dataclass(slots=True)
class EnuReference(Message):
    """p_ref: the origin of the enu frame, the first valid fix; latched so every service shares one origin."""

    FRAME = "ecef"
    lat: float = field(f64(), "[rad]")
    lon: float = field(f64(), "[rad]")
    alt: float = field(f64(), "[m]")
    ecef: np.ndarray = field(array("<f8", (3,)), "[m]")


@dataclass(slots=True)
class Heading(Message):
    """Dual-antenna GNSS heading: yaw of the antenna baseline in enu (from east, counter-clockwise)."""

    FRAME = "enu"
    heading: float = field(f64(), "[rad]")
    std: float = field(f64(), "[rad]")


@dataclass(slots=True)
class Imu(Message):
    FRAME = "body"
    accel: np.ndarray = field(array("<f8", (3,)), "specific force [m/s^2]")
    gyro: np.ndarray = field(array("<f8", (3,)), "angular rate [rad/s]")
    mag: np.ndarray = field(array("<f8", (3,), nan_ok=True), "[T]; NaN where the device has none")
    temperature: float = field(f64(nan_ok=True), "[deg C]")


@dataclass(slots=True)
class InsSolution(Message):
    """The VN-300's own INS output (a baseline for the estimator)."""

    FRAME = "enu"
    lat: float = field(f64(), "[rad]")
    lon: float = field(f64(), "[rad]")
    alt: float = field(f64(), "[m]")
    enu: np.ndarray = field(array("<f8", (3,), nan_ok=True), "[m]")
    ypr: np.ndarray = field(array("<f8", (3,)), "VectorNav yaw (from north, clockwise), pitch, roll [rad]")
    vel_ned: np.ndarray = field(array("<f8", (3,)), "[m/s]")
    status: int = field(integer(0, U16), "InsStatus bits")
    pos_u: float = field(f64(nan_ok=True), "position uncertainty [m]")
    vel_u: float = field(f64(nan_ok=True), "velocity uncertainty [m/s]")


# --- LiDAR -------------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class PointCloud(Message):
    """Points of one sweep (or a decimated view of them). time_offset_ns is relative to header.stamp."""

    FRAME = "lidar"
    xyz: np.ndarray = field(array("<f4", (-1, 3)), "[m]")
    intensity: np.ndarray = field(array("<f4", (-1,)), "reflectivity")
    ring: np.ndarray = field(array("<u2", (-1,)))
    time_offset_ns: np.ndarray = field(array("<i8", (-1,)))


@dataclass(slots=True)
class Cones(Message):
    """Cones detected in one scan, in body at the scan's stamp."""

    FRAME = "body"
    xy: np.ndarray = field(array("<f8", (-1, 2)), "[m]")
    cov: np.ndarray = field(array("<f8", (-1, 2, 2)), "[m^2]")
    colour: np.ndarray = field(array("<u1", (-1,)), "ConeColour codes")
    colour_confidence: np.ndarray = field(array("<f4", (-1,)), "0..1")
    points: np.ndarray = field(array("<u2", (-1,)), "points in the cluster")


@dataclass(slots=True)
class LidarOdometry(Message):
    """Relative motion from stamp_from to header.stamp, expressed in body at stamp_from."""

    FRAME = "body"
    stamp_from: int = field(integer(0))
    delta: np.ndarray = field(array("<f8", (3,)), "dx, dy [m], dtheta [rad]")
    cov: np.ndarray = field(array("<f8", (3, 3)))


# --- estimates ---------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class VehicleState(Message):
    """EKF output: x = [p_x, p_y, theta, v_x, v_y, r]; p, theta in enu, v, r in body."""

    FRAME = "enu"
    x: np.ndarray = field(array("<f8", (6,)))
    cov: np.ndarray = field(array("<f8", (6, 6)))
    flags: int = field(integer(0, U32), "StateFlags bits")
    newest_age_ns: int = field(integer(-(2**62), 2**62), "stamp minus the newest measurement used")
    accel: np.ndarray = field(array("<f8", (2,)), "specific force input at stamp [m/s^2]")


@dataclass(slots=True)
class FilterSnapshot(Message):
    """The estimator's whole filter at header.stamp (every state, the biases too), published a few times a second
    and latched: a restarted estimator carries on with it instead of learning its bias states anew. x and cov
    follow `states`; a snapshot whose states are not the receiver's own is refused, never misapplied."""

    FRAME = "enu"
    states: str = field(text(256), "state names in order, comma-separated, e.g. p_x,p_y,theta,v_x,v_y,r,b_g,b_x,b_y")
    x: np.ndarray = field(array("<f8", (-1,)), "p, theta in enu, v, r in body, then the biases (b_g [rad/s], b [m])")
    cov: np.ndarray = field(array("<f8", (-1, -1)), "covariance of x")
    accel: np.ndarray = field(array("<f8", (2,)), "specific force input held at stamp [m/s^2]")


# header.frame of a map fixed for localisation (frozen after the loop closure, or given at start), and of the SLAM
# poses localised on it (its frame: enu as the estimator had it while mapping); without it, a map being built
FROZEN_MAP_FRAME = "enu/frozen"


@dataclass(slots=True)
class ConeMap(Message):
    """A map of cones in enu: the SLAM map, or the true cone map of the simulator (header.frame FROZEN_MAP_FRAME
    once fixed)."""

    FRAME = "enu"
    ids: np.ndarray = field(array("<u4", (-1,)))
    xy: np.ndarray = field(array("<f8", (-1, 2)), "[m]")
    cov: np.ndarray = field(array("<f8", (-1, 2, 2)), "[m^2]")
    colour: np.ndarray = field(array("<u1", (-1,)), "ConeColour codes")
    sightings: np.ndarray = field(array("<u4", (-1,)))


@dataclass(slots=True)
class Pose2D(Message):
    """SLAM's pose of the body origin in its map's frame; header.frame FROZEN_MAP_FRAME while it localises on a
    frozen map (the estimator fuses only those: services/estimator/map_frame.py), else enu (mapping)."""

    FRAME = "enu"
    pose: np.ndarray = field(array("<f8", (3,)), "x, y [m], theta [rad]")
    cov: np.ndarray = field(array("<f8", (3, 3)))


@dataclass(slots=True)
class TruthState(Message):
    """Simulator ground truth at the body origin (the IMU)."""

    FRAME = "enu"
    pose: np.ndarray = field(array("<f8", (3,)), "x, y [m], theta [rad] in enu")
    vel: np.ndarray = field(array("<f8", (2,)), "v_x, v_y in body [m/s]")
    yaw_rate: float = field(f64(), "[rad/s]")
    accel: np.ndarray = field(array("<f8", (2,)), "specific force in body [m/s^2]")
    wheel_omega: np.ndarray = field(array("<f8", (4,)), "fl, fr, rl, rr [rad/s]")
    steering: float = field(f64(), "road-wheel angle [rad]")
    brakes: np.ndarray = field(array("<f8", (2,)), "front, rear [Pa]")
    slip_angle: float = field(f64(), "body slip angle [rad]")
    lap: int = field(integer(0, U16))


# --- operations --------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class Clock(Message):
    """Simulated time (ROS's /clock): published by the live simulator every `period_ns` of simulated time, right
    before the emissions of that instant. stamp: the simulated time on the global base (GPS ns). Services in
    the simulated-time mode ([runtime] clock = "sim", services/runtime/clock.py) take their receive stamps
    from it instead of the host clock."""

    FRAME = "time"
    period_ns: int = field(integer(1, 10**10), "simulated time between two clock messages")
    speed: float = field(f64(), "the simulator's configured real-time factor (it may run slower)")


@dataclass(slots=True)
class Health(Message):
    """Published by every service at 1 Hz. stamp: wall clock (Unix ns) of the report."""

    FRAME = "health"
    service: str = field(text(64))
    pid: int = field(integer(0))
    uptime_s: float = field(f64())
    in_rates: dict = field(counters(), "per input key [Hz]")
    out_rates: dict = field(counters(), "per output key [Hz]")
    counts: dict = field(counters(), "received, published, rejected, late, undecodable, ...")
    latency_p50_ms: float = field(f64(nan_ok=True))
    latency_p99_ms: float = field(f64(nan_ok=True))
    last_error: str = field(text(1024))
    details: dict = field(counters(), "service-specific figures, e.g. clock sync residual")


@dataclass(slots=True)
class CanCommand(Message):
    """A request to send a frame on a bus, encoded by the gateway from the DBC, allow-list permitting."""

    FRAME = "can"
    bus: str = field(text(32))
    message: str = field(text(128), "DBC message name")
    signals: dict = field(counters(), "signal name -> physical value")


@dataclass(slots=True)
class PlannedPath(Message):
    """The planner's path on the SLAM map (the estimator's enu): points in driving order from the car and the speed
    to drive at each; `finishing`: the path ends where the car is to stop (the mission's laps are done)."""

    FRAME = "enu"
    xy: np.ndarray = field(array("<f8", (-1, 2)), "[m]")
    speed: np.ndarray = field(array("<f8", (-1,)), "[m/s]")
    closed: bool = field(boolean(), "a whole lap: the path continues from its end to its start")
    crossings: int = field(integer(0, U16), "timing-line crossings the planner counted")
    finishing: bool = field(boolean())


@dataclass(slots=True)
class AutonomousStatus(Message):
    """The autonomous system's state (DV_AS_State: 1 off, 2 ready, 3 driving, 4 emergency, 5 finished), its
    mission and why it last changed."""

    FRAME = "body"
    state: int = field(integer(1, 5))
    mission: str = field(text(32))
    reason: str = field(text(128))


ALL_TYPES: tuple[type[Message], ...] = tuple(
    v for v in list(globals().values()) if isinstance(v, type) and issubclass(v, Message) and v is not Message
)
