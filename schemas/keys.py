"""Key expressions of every stream, defined once, and the message type each one carries.

A key with a ``{name}`` part is a family (one key per bus, antenna or service): build it with ``.key(...)``,
subscribe to all of it with ``.pattern`` (``*`` in that chunk). ``type_for(key)`` resolves a concrete key to
its message type, which is how recordings and ``fsd echo`` decode what they see.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from schemas import messages as m
from schemas.codec import Message

ROOT = "fsd"
KEY_CACHE = 4096  # concrete keys remembered by stream_for / is_latched


@dataclass(frozen=True, slots=True)
class Stream:
    template: str
    type: type[Message]
    doc: str = ""

    @property
    def pattern(self) -> str:
        """Zenoh key expression matching every key of the family."""
        return "/".join("*" if c.startswith("{") else c for c in self.template.split("/"))

    def key(self, *args: object, **kwargs: object) -> str:
        """The concrete key, e.g. RAW_CAN.key(bus="vehicle") -> fsd/raw/can/vehicle."""
        if args:
            names = [c[1:-1] for c in self.template.split("/") if c.startswith("{")]
            kwargs = dict(zip(names, args, strict=True)) | kwargs
        k = self.template.format(**kwargs)
        if any(not c or "*" in c or "$" in c or "?" in c or "#" in c for c in k.split("/")):
            raise ValueError(f"invalid key chunk in {k!r}")
        return k

    def matches(self, key: str) -> bool:
        t, k = self.template.split("/"), key.split("/")
        return len(t) == len(k) and all(a == b or (a.startswith("{") and b) for a, b in zip(t, k, strict=True))


RAW_CAN = Stream("fsd/raw/can/{bus}", m.CanFrame, "every CAN frame of a bus as received")
RAW_VN300 = Stream("fsd/raw/vn300", m.RawPacket, "VN-300 serial/UDP bytes as read")
RAW_OUSTER_LIDAR = Stream("fsd/raw/ouster/lidar", m.RawPacket, "Ouster lidar UDP packets")
RAW_OUSTER_IMU = Stream("fsd/raw/ouster/imu", m.RawPacket, "Ouster IMU UDP packets")
RAW_OUSTER_META = Stream("fsd/raw/ouster/metadata", m.SensorMetadata, "Ouster sensor metadata JSON")

WHEELS = Stream("fsd/sensor/wheels", m.WheelSpeeds)
STEERING = Stream("fsd/sensor/steering", m.SteeringAngle)
BRAKES = Stream("fsd/sensor/brakes", m.BrakePressure)
CORREVIT = Stream("fsd/sensor/correvit", m.OpticalVelocity)
GNSS_TIME = Stream("fsd/time/gnss", m.GnssTime)
IMU = Stream("fsd/sensor/imu", m.Imu, "VN-300 IMU")
GNSS_FIX = Stream("fsd/sensor/gnss/{antenna}", m.GnssFix, "raw fix per antenna (1, 2)")
ENU_REF = Stream("fsd/ref/enu", m.EnuReference, "p_ref, the enu origin")
HEADING = Stream("fsd/sensor/heading", m.Heading, "dual-antenna heading")
INS = Stream("fsd/sensor/ins", m.InsSolution, "the VN-300's own INS solution")
LIDAR_POINTS = Stream("fsd/sensor/lidar/points", m.PointCloud, "full sweep, sensor frame")
LIDAR_IMU = Stream("fsd/sensor/lidar/imu", m.Imu, "the Ouster's IMU")

CONES = Stream("fsd/perception/cones", m.Cones)
LIDAR_ODOMETRY = Stream("fsd/perception/lidar/odometry", m.LidarOdometry)
LIDAR_OBSTACLES = Stream("fsd/perception/lidar/points", m.PointCloud, "non-ground points, decimated for viewers")

STATE = Stream("fsd/state", m.VehicleState)
ESTIMATOR_FILTER = Stream("fsd/estimator/filter", m.FilterSnapshot,
                          "the estimator's whole filter (bias states too), every snapshot_period_s: its warm restart")
SLAM_MAP = Stream("fsd/slam/map", m.ConeMap)
SLAM_POSE = Stream("fsd/slam/pose", m.Pose2D)

TRUTH_STATE = Stream("fsd/truth/state", m.TruthState)
TRUTH_CONES = Stream("fsd/truth/cones", m.ConeMap)
TRUTH_ORIGIN = Stream("fsd/truth/origin", m.EnuReference, "geodetic origin of the simulator's world frame")

HEALTH = Stream("fsd/health/{service}", m.Health)
CLOCK = Stream("fsd/clock", m.Clock, "simulated time of the live simulator ([runtime] clock = \"sim\")")
CAN_COMMAND = Stream("fsd/cmd/can/{bus}", m.CanCommand, "frames to send; allow-listed by the gateway")
PLANNED_PATH = Stream("fsd/planner/path", m.PlannedPath, "the path and speed profile the car follows")
AS_STATUS = Stream("fsd/control/status", m.AutonomousStatus, "the autonomous system's state and mission")
CAN_TX = Stream("fsd/tx/can/{bus}", m.CanFrame,
                "command frames the gateway wrote to a bus (encoded, allow-listed; counters and CRCs filled in)")

# Liveliness tokens (not messages): one per running service.
ALIVE = "fsd/alive/{service}"
ALIVE_PATTERN = "fsd/alive/*"
EVERYTHING = "fsd/**"

STREAMS: tuple[Stream, ...] = tuple(v for v in list(globals().values()) if isinstance(v, Stream))

# Latched streams: state a (re)started service needs to carry on: the sensor metadata (published once), the ENU
# origin (once a second), the estimator's last state and filter snapshot (its warm restart), SLAM's map (its
# restart carries on with it). Every node keeps the last sample of each it published or received and answers
# queries on it (the recorder and the supervisor hold them all); a node queries those among its inputs when it
# starts (services/runtime/latch.py), so a restart does not wait for a publisher that already spoke.
LATCHED: tuple[Stream, ...] = (RAW_OUSTER_META, ENU_REF, STATE, ESTIMATOR_FILTER, SLAM_MAP)


@functools.lru_cache(maxsize=KEY_CACHE)
def is_latched(key: str) -> bool:
    return any(s.matches(key) for s in LATCHED)


@functools.lru_cache(maxsize=KEY_CACHE)
def stream_for(key: str) -> Stream | None:
    """The stream a concrete key belongs to, or None for a key outside the schema. Cached: every decode asks,
    and matching ~40 templates chunk by chunk cost up to 30 µs a message (the keys a car uses are a few dozen;
    the cache's bound keeps a peer publishing random keys from growing it)."""
    for s in STREAMS:
        if s.matches(key):
            return s
    return None


def type_for(key: str) -> type[Message] | None:
    s = stream_for(key)
    return s.type if s else None


# Zenoh QoS of every stream (services/runtime/node.py declares each publisher with it). Priorities: commands
# first, then the state and the clock (what the car acts on), the sensors the state is made of, then perception
# and SLAM, then the bulk (points, raw Ouster packets): under congestion a higher priority's batches leave
# first. Congestion control: BLOCK for every stream, since the consumers that must not lose anything (the
# recorder, the estimator) are on the car; a subscriber that may miss samples (the laptop) is served by the
# router, which overrides its egress to DROP and downsamples it (deploy/zenoh/router.json5 "qos" and
# "downsampling"), so a slow laptop never pushes back on the car. Names are zenoh.Priority members.
PRIORITIES: tuple[tuple[str, str], ...] = (  # (key expression prefix, priority), first match wins
    ("fsd/cmd/", "REAL_TIME"),
    ("fsd/tx/", "REAL_TIME"),
    ("fsd/state", "INTERACTIVE_HIGH"),
    ("fsd/clock", "INTERACTIVE_HIGH"),
    ("fsd/sensor/lidar/points", "DATA_LOW"),
    ("fsd/perception/lidar/points", "DATA_LOW"),
    ("fsd/raw/ouster/", "DATA_LOW"),
    ("fsd/sensor/", "DATA_HIGH"),
    ("fsd/raw/", "DATA_HIGH"),
    ("fsd/time/", "DATA_HIGH"),
    ("fsd/ref/", "DATA_HIGH"),
)
DEFAULT_PRIORITY = "DATA"  # cones, lidar odometry, SLAM, the filter snapshot, health, truth


def priority_for(key: str) -> str:
    """The zenoh.Priority name a key is published with."""
    return next((p for prefix, p in PRIORITIES if key.startswith(prefix)), DEFAULT_PRIORITY)
