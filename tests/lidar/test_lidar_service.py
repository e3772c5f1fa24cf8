"""The lidar service core on a simulated OS1-64 autocross: detection, colour, position, timing, robustness."""

from __future__ import annotations

import numpy as np
import pytest
from simdrive import simulate

from schemas import Header, decode, encode, keys
from schemas import messages as m
from schemas.enums import ConeColour
from services.common.record import Record
from services.lidar.core import LidarCore
from services.lidar.lidar_eval import evaluate_lidar
from services.lidar.motion import relative_pose
from services.lidar.odometry import OdometryParams
from services.lidar.settings import TrackParams, from_config
from services.runtime.carconfig import load
from services.runtime.harness import drive

NO_ODO = OdometryParams(enabled=False)


@pytest.fixture(scope="module")
def cfg():
    return load()


@pytest.fixture(scope="module")
def autocross():
    return simulate("1024x10", seconds=2.0, start_s=1.0, seed=3)


def run(cfg, records, **overrides):
    core = LidarCore(from_config(cfg, **{"odometry": NO_ODO, **overrides}))
    return core, list(drive(core, records))


def figures(out, d, cfg):
    return evaluate_lidar(out + d.records, sensor_xy=cfg.mounting("lidar").xy)["lidar"]


def test_autocross_detection_meets_targets(cfg, autocross):
    core, out = run(cfg, autocross.records, motion="truth")
    f = figures(out, autocross, cfg)
    assert f["scans"] == 20
    r = f["recall_by_range"]
    n = f["true_cones_by_range"]
    assert n["0-5"] > 50 and n["5-10"] > 50 and n["10-15"] > 50
    within10 = (r["0-5"] * n["0-5"] + r["5-10"] * n["5-10"]) / (n["0-5"] + n["5-10"])
    mid = (r["10-15"] * n["10-15"] + r["15-20"] * n["15-20"]) / (n["10-15"] + n["15-20"])
    assert within10 >= 0.98
    assert mid >= 0.9
    assert f["precision"] >= 0.99
    c = f["colour_accuracy_by_range"]
    assert min(c["0-5"], c["5-10"]) >= 0.95
    assert f["position_error_m"]["median"] < 0.05 and f["position_error_m"]["p95"] < 0.12
    assert core.counts["rejected"] == 0 and core.counts["motion_uncorrected"] == 0


def test_cones_at_range_recall_and_tracked_colour(cfg, autocross):
    """10-20 m a cone spans 1-2 rings: one scan's colour is mostly UNKNOWN there; the tracks' is right."""
    f = figures(run(cfg, autocross.records, motion="truth")[1], autocross, cfg)
    r, c = f["recall_by_range"], f["colour_accuracy_by_range"]
    assert f["true_cones_by_range"]["15-20"] > 90
    assert r["10-15"] >= 0.98 and r["15-20"] >= 0.92  # 0.99, 0.94 (0.97, 0.86 with the old check limits)
    assert c["10-15"] >= 0.95 and c["15-20"] >= 0.93  # 0.97, 0.96
    assert f["precision"] >= 0.99
    tracks = TrackParams(enabled=False)
    one = figures(run(cfg, autocross.records, motion="truth", tracks=tracks)[1], autocross, cfg)
    assert one["colour_accuracy_by_range"]["10-15"] < 0.6 and one["colour_accuracy_by_range"]["15-20"] < 0.4


def test_estimator_state_corrects_like_truth_and_none_does_not(cfg, autocross):
    _, truth = run(cfg, autocross.records, motion="truth")
    _, state = run(cfg, autocross.records, motion="state")
    assert [r.payload for r in truth if r.key == keys.CONES.key()] == \
        [r.payload for r in state if r.key == keys.CONES.key()]
    _, none = run(cfg, autocross.records, motion="none")
    assert figures(none, autocross, cfg)["precision"] < 0.8  # 1.5 m of motion per sweep smears the cones


def test_harness_is_deterministic(cfg, autocross):
    _, a = run(cfg, autocross.records, motion="truth", odometry=OdometryParams())
    _, b = run(cfg, autocross.records, motion="truth", odometry=OdometryParams())
    assert [(r.key, r.payload, r.stamp) for r in a] == [(r.key, r.payload, r.stamp) for r in b]
    assert {r.key for r in a} == {keys.CONES.key(), keys.LIDAR_OBSTACLES.key(), keys.LIDAR_ODOMETRY.key()}


def test_outputs_are_stamped_on_the_global_base_in_body(cfg, autocross):
    _, out = run(cfg, autocross.records, motion="truth")
    cones = [decode(r.key, r.payload) for r in out if r.key == keys.CONES.key()]
    sim = autocross.sim
    last_cols = [int(r.stamp) for r in autocross.records if r.key == keys.RAW_OUSTER_LIDAR.key()]
    assert all(c.header.frame == "body" for c in cones)
    # the packets carry the sensor clock (12.5 s off, -30 ppm); the stamp is the sweep's newest column on the
    # global base, which the simulation received 0.1 ms later: within 0.2 ms
    rx_last = np.array(last_cols[63::64])
    stamps = np.array([c.header.stamp for c in cones])
    assert np.all(np.abs(rx_last - stamps) < 200_000)
    pts = [decode(r.key, r.payload) for r in out if r.key == keys.LIDAR_OBSTACLES.key()]
    assert len(pts) == 20 and all(len(p.xyz) > 50 for p in pts)
    assert all(p.time_offset_ns.max() <= 0 and p.time_offset_ns.min() > -sim.period_ns for p in pts)


def test_odometry_matches_true_relative_motion(cfg, autocross):
    _, out = run(cfg, autocross.records, motion="truth", odometry=OdometryParams())
    st = autocross.states

    def pose(t):
        return np.array([np.interp(t, st[:, 0], st[:, i]) for i in (1, 2, 3)])

    odo = [decode(r.key, r.payload) for r in out if r.key == keys.LIDAR_ODOMETRY.key()]
    assert len(odo) == 19
    err = np.array([o.delta - relative_pose(pose(o.stamp_from), pose(o.header.stamp)) for o in odo])
    assert np.all(np.abs(err[:, :2]) < 0.08) and np.all(np.abs(err[:, 2]) < 0.01)
    assert all(np.all(np.linalg.eigvalsh(o.cov) > 0) for o in odo)


def _parked(cones_xy, colours, seconds=0.3):
    st = np.zeros((400, 7))  # standing still: a state every 10 ms (the simulator records every 5th)
    from services.common.timebase import SIM_EPOCH_NS
    st[:, 0] = SIM_EPOCH_NS + np.arange(400) * 1e7
    return simulate("1024x10", seconds=seconds, start_s=1.0, seed=5, cones=(cones_xy, colours), states=st)


def test_every_colour_class_is_told_apart_when_parked(cfg):
    rng = np.random.default_rng(1)
    classes = [ConeColour.BLUE, ConeColour.YELLOW, ConeColour.ORANGE, ConeColour.BIG_ORANGE]
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    dist = np.tile([3.0, 5.5, 8.0], 8) + rng.uniform(-0.3, 0.3, 24)
    xy = np.column_stack([1.35 + dist * np.cos(ang), dist * np.sin(ang)])
    col = np.array([classes[i % 4] for i in range(24)])
    d = _parked(xy, col)
    _, out = run(cfg, d.records, motion="truth")
    cones = [decode(r.key, r.payload) for r in out if r.key == keys.CONES.key()]
    assert len(cones) == 3
    for c in cones:
        assert len(c.xy) == 24
        near = np.argmin(np.hypot(*(c.xy[:, None, :] - xy[None]).transpose(2, 0, 1)), axis=1)
        assert np.hypot(*(c.xy - xy[near]).T).max() < 0.06
        assert np.array_equal(c.colour, col[near])
        assert c.colour_confidence.min() > 0.6
        assert np.all(c.points >= 5)


def test_bad_input_is_counted_not_raised(cfg, autocross):
    meta = next(r for r in autocross.records if r.key == keys.RAW_OUSTER_META.key())
    lidar = [r for r in autocross.records if r.key == keys.RAW_OUSTER_LIDAR.key()]
    core = LidarCore(from_config(cfg, odometry=NO_ODO, motion="none"))
    lk, ik, mk = keys.RAW_OUSTER_LIDAR.key(), keys.RAW_OUSTER_IMU.key(), keys.RAW_OUSTER_META.key()
    good = decode(lk, lidar[0].payload)
    # before the metadata a packet is held for it, not rejected (tests/lidar/test_metadata_wait.py)
    assert list(core.handle(lk, good)) == [] and core.details()["metadata_wait.held"] == 1
    assert core.counts["rejected"] == 0
    core.handle(mk, m.SensorMetadata(source="x", json="{not json"))
    core.handle(mk, m.SensorMetadata(source="x", json='{"lidar_mode": "1024x10"}'))
    assert core.counts["rejected.bad_metadata"] == 2
    bad_profile = decode(mk, meta.payload)
    bad_profile.json = bad_profile.json.replace('"LEGACY"', '"RNG99_UNKNOWN"')
    core.handle(mk, bad_profile)
    assert core.counts["rejected.bad_metadata"] == 3
    core.handle(mk, decode(mk, meta.payload))
    assert core.counts["metadata_wait.released"] == 1 and "metadata_wait.held" not in core.details()
    for data in (good.data[:-1], good.data + b"\0", b"", b"\xff" * 48):
        core.handle(lk, m.RawPacket(header=Header(good.header.stamp), source="x", data=data, rx_time_ns=0))
    assert core.counts["rejected.bad_packet"] == 4
    for data in (b"\0" * 47, good.data):
        core.handle(ik, m.RawPacket(header=Header(good.header.stamp), source="x", data=data, rx_time_ns=0))
    assert core.counts["rejected.bad_imu_packet"] == 2
    # a sweep whose even packets have their columns marked invalid: counted, processed, no crash
    out = []
    for i, r in enumerate(lidar[:64]):
        msg = decode(lk, r.payload)
        if i % 2 == 0:
            raw = bytearray(msg.data)
            fmt = core.format
            for c in range(fmt.columns_per_packet):
                end = (c + 1) * fmt.column_size
                raw[end - 4:end] = b"\0\0\0\0"
            msg.data = bytes(raw)
        out += core.handle(lk, msg)
    assert core.details()["scan.invalid_columns"] == 32 * 16
    assert [k for k, _ in out] == [keys.CONES.key(), keys.LIDAR_OBSTACLES.key()]
    assert core.counts["rejected"] == 3 + 4 + 2


def test_lidar_imu_packets_become_body_frame_imu(cfg, autocross):
    from types import SimpleNamespace
    sim = autocross.sim
    core = LidarCore(from_config(cfg, odometry=NO_ODO), metadata_json=sim.metadata_json())
    truth = SimpleNamespace(yaw_rate=0.5, ax=1.0, ay=2.0)
    t = int(autocross.states[10, 0])
    pkt = sim.imu_packet(t, truth)
    out = core.handle(keys.RAW_OUSTER_IMU.key(), m.RawPacket(header=Header(t + 50_000), source="s", data=pkt,
                                                             rx_time_ns=0))
    (key, imu), = out
    assert key == keys.LIDAR_IMU.key() and imu.header.frame == "body"
    assert abs(imu.header.stamp - t) <= 50_001
    assert np.allclose(imu.gyro, [0, 0, 0.5], atol=0.02)
    px, py, _ = sim._imu_xyz
    assert np.allclose(imu.accel, [1.0 - 0.25 * px, 2.0 - 0.25 * py, 9.80665], atol=0.1)
    encode(imu, key)


def test_real_pcap_goes_through_the_core(cfg):
    from ouster_fixtures import PCAP, REDUCED_JSON

    from services.lidar.pcap import PcapReader
    core = LidarCore(from_config(cfg, odometry=OdometryParams(), motion="none"),
                     metadata_json=REDUCED_JSON.read_text())
    recs = []
    with open(PCAP, "rb") as f:
        for i, dg in enumerate(PcapReader(f)):
            key = keys.RAW_OUSTER_LIDAR.key() if dg.dst_port == 7502 else keys.RAW_OUSTER_IMU.key()
            msg = m.RawPacket(header=Header(dg.timestamp_ns), source=f"pcap:{dg.dst_port}", data=dg.payload,
                              rx_time_ns=dg.timestamp_ns)
            recs.append(Record(key, encode(msg, key), dg.timestamp_ns, dg.timestamp_ns, i))
    out = list(drive(core, recs))
    cones = [decode(r.key, r.payload) for r in out if r.key == keys.CONES.key()]
    assert len(cones) == 1
    assert core.counts["rejected"] == 0 and core.counts["handler_errors"] == 0
    assert core.details()["scan.scans"] == 1
    pts = next(decode(r.key, r.payload) for r in out if r.key == keys.LIDAR_OBSTACLES.key())
    assert len(pts.xyz) > 1000  # a real scene: walls, people, cars
