"""A small synthetic run (states on a circle, truth in an offset frame, cones, LiDAR, health) and an .rrd reader."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from schemas import Header, encode, keys
from schemas import messages as m
from schemas.enums import ConeColour
from services.common.geodesy import EnuFrame, lla_to_ecef
from services.common.record import Record
from services.common.timebase import SIM_EPOCH_NS
from services.recorder.mcap_io import McapSink

T0 = SIM_EPOCH_NS
MS = 1_000_000
RADIUS, SPEED = 20.0, 10.0
OMEGA = SPEED / RADIUS
TRUTH_LLA = (math.radians(48.0), math.radians(11.0), 500.0)
REF_OFFSET = (5.0, 3.0, 0.0)  # the estimator's p_ref in the truth frame [m]
BIAS = np.array([0.3, 0.0])  # estimate = truth + bias (enu) [m]


@dataclass(frozen=True)
class Run:
    path: Path
    n_states: int
    first: int
    last: int
    n_lidar: int
    lidar_points: int
    cones_enu: dict[int, np.ndarray]  # scan stamp -> the cones it saw, in the estimator's enu


def truth_pose(t_ns: int) -> np.ndarray:
    """Truth on a circle about (0, RADIUS) in the truth frame, driving counter-clockwise from the origin."""
    a = OMEGA * (t_ns - T0) / 1e9
    return np.array([RADIUS * math.sin(a), RADIUS * (1 - math.cos(a)), a])


def enu_ref_frame() -> EnuFrame:
    return EnuFrame(*EnuFrame(*TRUTH_LLA).to_lla(*REF_OFFSET))


def to_estimator(xy: np.ndarray) -> np.ndarray:
    """Truth-frame points -> the estimator's enu, through ECEF (independent of the viewer's own fit)."""
    pts = np.column_stack([xy, np.zeros(len(xy))])
    return enu_ref_frame().ecef_to_enu(EnuFrame(*TRUTH_LLA).enu_to_ecef(pts))[:, :2]


def true_cones() -> tuple[np.ndarray, np.ndarray]:
    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    inner = np.column_stack([(RADIUS - 1.5) * np.sin(a), RADIUS - (RADIUS - 1.5) * np.cos(a)])
    outer = np.column_stack([(RADIUS + 1.5) * np.sin(a), RADIUS - (RADIUS + 1.5) * np.cos(a)])
    colour = np.r_[np.full(40, ConeColour.BLUE), np.full(40, ConeColour.YELLOW)].astype(np.uint8)
    return np.r_[inner, outer], colour


def enu_reference(lat: float, lon: float, alt: float, stamp: int) -> m.EnuReference:
    return m.EnuReference(header=Header(stamp), lat=lat, lon=lon, alt=alt,
                          ecef=np.asarray(lla_to_ecef(lat, lon, alt), float))


def estimate_at(t: int) -> np.ndarray:
    p = truth_pose(t)
    xy = to_estimator(p[:2][None])[0] + BIAS
    return np.array([xy[0], xy[1], p[2]])


def build_run(path: Path, seconds: float = 4.0) -> Run:
    """100 Hz state and truth, 10 Hz cones and LiDAR, 2 Hz SLAM map, 1 Hz health; p_ref known only at 0.5 s."""
    recs: list[Record] = []
    seq: dict[str, int] = {}

    def put(key: str, msg: m.Message, latency_ms: float = 0.0, received: int | None = None) -> None:
        msg.header.seq = seq[key] = seq.get(key, -1) + 1
        recv = (msg.header.stamp if received is None else received) + int(latency_ms * MS)
        recs.append(Record(key, encode(msg, key), msg.header.stamp, recv, msg.header.seq))

    cones_xy, colour = true_cones()
    put(keys.TRUTH_ORIGIN.key(), enu_reference(*TRUTH_LLA, T0))
    put(keys.TRUTH_CONES.key(), m.ConeMap(header=Header(T0), ids=np.arange(80, dtype=np.uint32), xy=cones_xy,
                                          cov=np.zeros((80, 2, 2)), colour=colour, sightings=np.zeros(80, np.uint32)))
    ref = enu_ref_frame()
    n = int(seconds * 100)
    cov = np.diag([0.04, 0.01, 0.001, 0.01, 0.01, 0.001])
    rng = np.random.default_rng(7)
    cones_enu: dict[int, np.ndarray] = {}
    lidar_points = 10_000
    for i in range(n):
        t = T0 + i * 10 * MS
        p = truth_pose(t)
        put(keys.TRUTH_STATE.key(), m.TruthState(
            header=Header(t), pose=p, vel=np.array([SPEED, 0.0]), yaw_rate=OMEGA, accel=np.array([0.0, SPEED * OMEGA]),
            wheel_omega=np.full(4, SPEED / 0.25), steering=0.05, brakes=np.zeros(2), slip_angle=0.0, lap=0))
        if i == 50:
            put(keys.ENU_REF.key(), enu_reference(ref.lat0, ref.lon0, ref.alt0, t))
        put(keys.STATE.key(), m.VehicleState(header=Header(t), x=np.r_[estimate_at(t), SPEED, 0.2, OMEGA], cov=cov,
                                             flags=0, newest_age_ns=0, accel=np.zeros(2)), latency_ms=3)
        if i % 10 == 5:  # scans between two states: the viewer interpolates the pose
            ts = t + 5 * MS
            est = estimate_at(ts)
            enu = to_estimator(cones_xy)
            near = np.hypot(*(enu - est[:2]).T) < 12.0
            d = enu[near] - est[:2]
            c, s = math.cos(est[2]), math.sin(est[2])
            body = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
            cones_enu[ts] = enu[near]
            k = int(near.sum())
            put(keys.CONES.key(), m.Cones(header=Header(ts), xy=body, cov=np.tile(np.eye(2) * 0.01, (k, 1, 1)),
                                          colour=colour[near], colour_confidence=np.ones(k, np.float32),
                                          points=np.full(k, 30, np.uint16)), latency_ms=1)
            xyz = rng.normal(size=(lidar_points, 3)).astype(np.float32)
            put(keys.LIDAR_OBSTACLES.key(), m.PointCloud(
                header=Header(ts, frame="body"), xyz=xyz, intensity=np.ones(lidar_points, np.float32),
                ring=np.zeros(lidar_points, np.uint16), time_offset_ns=np.zeros(lidar_points, np.int64)), latency_ms=1)
        if i % 50 == 0:
            put(keys.SLAM_MAP.key(), m.ConeMap(header=Header(t), ids=np.arange(80, dtype=np.uint32),
                                               xy=to_estimator(cones_xy), cov=np.zeros((80, 2, 2)), colour=colour,
                                               sightings=np.ones(80, np.uint32)), latency_ms=5)
        if i % 100 == 99:
            put(keys.HEALTH.key(service="estimator"), m.Health(
                header=Header(1_700_000_000 * 10**9 + i * 10 * MS), service="estimator", pid=42, uptime_s=i / 100,
                in_rates={"fsd/sensor/imu": 100.0}, out_rates={"fsd/state": 100.0},
                counts={"rejected": 2, "late": i // 100}, latency_p50_ms=1.5, latency_p99_ms=4.0,
                last_error="gnss gate" if i == 199 else "", details={}), latency_ms=2, received=t)
    recs.append(Record(keys.STATE.key(), b"\x93garbage", T0 + 20 * MS, T0 + 20 * MS, 0))
    recs.append(Record("fsd/not/a/key", b"\x80", T0 + 30 * MS, T0 + 30 * MS, 0))
    recs.sort(key=lambda r: r.log_time)
    with McapSink(path) as sink:
        sink.write_all(recs)
    lidar_scans = len(cones_enu)
    return Run(path, n, T0, T0 + (n - 1) * 10 * MS, lidar_scans, lidar_points, cones_enu)


@pytest.fixture(scope="session")
def run(tmp_path_factory) -> Run:
    return build_run(tmp_path_factory.mktemp("viewer") / "rec.mcap")


@dataclass
class Entity:
    stamps: list[int]  # unix ns on the `stamp` timeline (empty for static)
    columns: dict[str, list]  # component -> one value per row
    log_times: list[int] = field(default_factory=list)  # rerun's log_time per row (unix ns): when it was logged


def read_rrd(path: Path) -> dict[str, Entity]:
    """Every entity of the first recording of an .rrd, read with rerun's own reader, rows sorted by stamp."""
    from rerun.chunk import RrdReader

    out: dict[str, Entity] = {}
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        names = rb.schema.names
        e = out.setdefault(chunk.entity_path, Entity([], {}))
        if "stamp" in names:
            e.stamps += [int(v.value) for v in rb.column("stamp")]
            if "log_time" in names:
                e.log_times += [int(v.value) for v in rb.column("log_time")]
        for n in names:
            if n.startswith("rerun.") or n in ("stamp", "log_time"):
                continue
            e.columns.setdefault(n, []).extend(rb.column(n).to_pylist())
    for e in out.values():
        if e.stamps:
            order = np.argsort(e.stamps, kind="stable")
            e.stamps = [e.stamps[i] for i in order]
            e.log_times = [e.log_times[i] for i in order] if len(e.log_times) == len(order) else e.log_times
            e.columns = {k: [v[i] for i in order] for k, v in e.columns.items()}
    return out
