"""The simulated OS1-64: packets decoded with the lidar service's own decoder and XyzLut land on the cones and
the ground of a known layout (static and driving), in plausible numbers, with the stripe pattern, the sensor
clock and the configured noise."""

from __future__ import annotations

import json
import math
import re
import socket
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from schemas.enums import ConeColour
from services.bench.lidar_sim import main as bench_main
from services.cli.main import main as cli_main
from services.lidar.ouster_meta import SensorInfo, nominal_sensor_info
from services.lidar.ouster_packets import PacketFormat, decode_imu_packet, decode_lidar_packet
from services.lidar.ouster_scan import LidarScan, ScanAssembler
from services.lidar.ouster_xyz import XyzLut
from services.runtime.carconfig import DEFAULT_PATH, ENV_OVERRIDES, CarConfig, ConfigError, load, rpy_matrix
from services.sim.lidar_model import DetectionParams, LidarModelError
from services.sim.lidar_sim import (
    METADATA_KEY,
    NOMINAL,
    LidarSim,
    LidarSimConfig,
    LidarSimError,
    SensorClock,
    UdpPacketSender,
)
from tests.data_paths import OUSTER_DATA

META = OUSTER_DATA / "2_1_2_os1-991913000010-64.json"
CAR = load()
MOUNT = CAR.mounting("lidar")
GROUND_Z = float(CAR.cad_to_body([0, 0, CAR.get("vehicle.ground_cad_z", float)])[2])
# Cone frustums as documented in lidar_model (base radius, top radius, height)
SMALL, BIG = (0.11, 0.02, 0.325), (0.14, 0.025, 0.505)
CLEAN = DetectionParams(range_std_m=0.0, dropout=0.0)
B, Y, OR, BO = (int(c) for c in (ConeColour.BLUE, ConeColour.YELLOW, ConeColour.ORANGE, ConeColour.BIG_ORANGE))


def shape(colour: int) -> tuple[float, float, float]:
    return BIG if colour == BO else SMALL


def make_sim(mode: str = "1024x10", detection: DetectionParams = CLEAN, cones=None, colours=None, seed: int = 7,
             clock: SensorClock | None = None) -> LidarSim:
    cfg = LidarSimConfig.from_car_config(CAR, lidar_mode=mode, metadata_path=META, detection=detection,
                                         **({"clock": clock} if clock else {}))
    return LidarSim(cfg, LAYOUT if cones is None else cones, COLOURS if colours is None else colours, seed)


def decode(sim: LidarSim, packets: list[bytes]) -> tuple[LidarScan, np.ndarray]:
    """Packets -> the assembled scan and its points in the sensor frame (H, W, 3), via the parsed metadata."""
    info = SensorInfo.from_json(sim.metadata_json())
    fmt = PacketFormat(info)
    asm = ScanAssembler(info)
    for p in packets:
        assert asm.add(decode_lidar_packet(p, fmt)) == []
    scan = asm.flush()
    assert scan is not None and scan.complete
    return scan, XyzLut(info).xyz(scan.range)


def to_enu(points: np.ndarray, poses: np.ndarray, rot: np.ndarray = MOUNT.rotation,
           xyz: np.ndarray = MOUNT.xyz) -> np.ndarray:
    """Sensor points (H, W, 3) -> enu (x, y, z in body height), column c with poses[c] = (x, y, yaw)."""
    body = points @ rot.T + xyz
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.stack([poses[:, 0] + c * body[..., 0] - s * body[..., 1],
                     poses[:, 1] + s * body[..., 0] + c * body[..., 1], body[..., 2]], axis=-1)


def surface_residual(p: np.ndarray, cones: np.ndarray, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) enu points -> (index of the nearest cone or -1 for ground, distance to that surface)."""
    d = np.hypot(p[:, None, 0] - cones[None, :, 0], p[:, None, 1] - cones[None, :, 1])
    k = d.argmin(1)
    dist = d[np.arange(len(p)), k]
    r0, r1, h = np.array([shape(c) for c in colours]).T[:, k]
    zr = p[:, 2] - GROUND_Z
    side = np.abs(dist - (r0 - (r0 - r1) * zr / h))
    cap = np.where(dist <= r1, np.abs(zr - h), np.inf)
    cone_res = np.minimum(side, cap)
    on_cone = (dist < r0 + 0.05) & (zr > 0.002) & (zr < h + 0.01)
    return np.where(on_cone, k, -1), np.where(on_cone, cone_res, np.abs(zr))


LAYOUT = np.array([[8.0, 1.5], [8.0, -1.5], [12.0, 1.6], [12.0, -1.6], [16.0, 2.0], [4.5, -3.0], [-3.0, 2.5]])
COLOURS = np.array([B, Y, OR, BO, B, Y, OR])
STATIC = (1.0, -0.5, 0.05)


def column_poses_linear(sim: LidarSim, t0: int, v: float, yaw0: float, r: float) -> np.ndarray:
    t = (t0 + np.arange(sim.info.columns_per_frame) * sim.period_ns // sim.info.columns_per_frame) * 1e-9
    yaw = yaw0 + r * t
    if r == 0:
        return np.stack([v * t * math.cos(yaw0), v * t * math.sin(yaw0), yaw], 1)
    return np.stack([v / r * (np.sin(yaw) - math.sin(yaw0)), -v / r * (np.cos(yaw) - math.cos(yaw0)), yaw], 1)


# --- packets -------------------------------------------------------------------------------------------------


def test_packets_are_legacy_frames_with_counting_frame_id() -> None:
    sim = make_sim()
    fmt = PacketFormat(sim.info)
    sweeps = [sim.sweep(k * sim.period_ns, lambda t: STATIC) for k in range(2)]
    for fid, packets in enumerate(sweeps):
        assert len(packets) == 64 and {len(p) for p in packets} == {12608}
        blocks = [decode_lidar_packet(p, fmt) for p in packets]
        assert {b.frame_id for b in blocks} == {fid}
        mid = np.concatenate([b.measurement_id for b in blocks])
        np.testing.assert_array_equal(mid, np.arange(1024))
        np.testing.assert_array_equal(np.concatenate([b.encoder for b in blocks]), 88 * np.arange(1024))
        assert all(b.valid.all() for b in blocks)


def test_empty_layout_sees_only_ground() -> None:
    sim = make_sim(cones=np.zeros((0, 2)), colours=[])
    scan, pts = decode(sim, sim.sweep(0, lambda t: STATIC))
    hit = scan.range > 0
    z = to_enu(pts, np.tile(STATIC, (1024, 1)))[hit][:, 2]
    assert hit.sum() > 5000 and np.abs(z - GROUND_Z).max() < 0.002
    assert set(np.unique(scan.reflectivity[hit])) == {12}  # the documented asphalt value


def test_metadata_is_the_real_beam_table_in_the_chosen_mode() -> None:
    real = json.loads(META.read_text())
    for mode, w in (("1024x10", 1024), ("2048x10", 2048), ("512x20", 512)):
        info = SensorInfo.from_json(make_sim(mode).metadata_json())
        assert info.lidar_mode == mode and info.columns_per_frame == w and info.udp_profile_lidar == "LEGACY"
        assert list(info.beam_altitude_angles) == real["beam_intrinsics"]["beam_altitude_angles"]
        assert list(info.beam_azimuth_angles) == real["beam_intrinsics"]["beam_azimuth_angles"]
        assert info.lidar_origin_to_beam_origin_mm == 12.163
        assert info.pixel_shift_by_row[0] == round(19 * w / 1024)
    with pytest.raises(LidarSimError):
        make_sim("2048x20")


def test_beam_tables_come_from_the_car_config() -> None:
    """deploy/car.toml names deploy/ouster/'s copy of the real tables (relative to the config file)."""
    path = CAR.resolve_path(METADATA_KEY)
    assert path == DEFAULT_PATH.parent / "ouster" / META.name and path.read_bytes() == META.read_bytes()
    info = LidarSimConfig.from_car_config(CAR).info
    assert list(info.beam_altitude_angles) == json.loads(META.read_text())["beam_intrinsics"]["beam_altitude_angles"]


def test_missing_beam_table_file_is_an_error_naming_it_and_the_key(tmp_path: Path) -> None:
    missing = tmp_path / "no_such_os1.json"
    with pytest.raises(ConfigError, match=re.escape(str(missing))) as err:
        LidarSimConfig.from_car_config(load(overrides={METADATA_KEY: str(missing)}))
    assert err.value.key == METADATA_KEY and METADATA_KEY in str(err.value)
    # the relative default resolves against the config file's own folder: a config copied without deploy/ouster/
    car = tmp_path / "car.toml"
    car.write_text(DEFAULT_PATH.read_text())
    with pytest.raises(ConfigError, match=re.escape(str(tmp_path / "ouster" / META.name))):
        LidarSim(load(car), LAYOUT, COLOURS)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match=re.escape(str(bad))):
        LidarSimConfig.from_car_config(load(overrides={METADATA_KEY: str(bad)}))
    with pytest.raises(LidarSimError, match=re.escape(str(missing))):
        LidarSimConfig.from_car_config(CAR, metadata_path=missing)  # an explicit path: same check, no key
    data = tomllib.loads(DEFAULT_PATH.read_text())
    del data["sim"]["lidar_metadata"]
    with pytest.raises(ConfigError, match=r"sim\.lidar_metadata: missing"):
        LidarSimConfig.from_car_config(CarConfig(data, DEFAULT_PATH))
    with pytest.raises(ConfigError, match=r"sim\.lidar_metadata: empty"):
        LidarSimConfig.from_car_config(load(overrides={METADATA_KEY: ""}))


def test_cli_reports_a_missing_beam_table_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "gone.json"
    monkeypatch.setenv(ENV_OVERRIDES, json.dumps({METADATA_KEY: str(missing)}))
    assert cli_main(["sim", "--track", "acceleration", "-o", str(tmp_path / "x.mcap")]) == 2
    msg = capsys.readouterr().err
    assert METADATA_KEY in msg and str(missing) in msg


def test_nominal_beam_tables_only_when_asked() -> None:
    info = LidarSimConfig.from_car_config(load(overrides={METADATA_KEY: NOMINAL})).info
    assert info.beam_altitude_angles == nominal_sensor_info().beam_altitude_angles
    explicit = LidarSimConfig.from_car_config(CAR, metadata_path=NOMINAL).info
    assert explicit.beam_altitude_angles == info.beam_altitude_angles and explicit.lidar_mode == info.lidar_mode
    assert LidarSimConfig.from_car_config(CAR).info.beam_altitude_angles != info.beam_altitude_angles


# --- geometry ------------------------------------------------------------------------------------------------


def test_static_points_lie_on_cones_and_ground() -> None:
    sim = make_sim()
    scan, pts = decode(sim, sim.sweep(0, lambda t: STATIC))
    hit = scan.range > 0
    enu = to_enu(pts, np.tile(STATIC, (1024, 1)))[hit]
    which, res = surface_residual(enu, LAYOUT, COLOURS)
    assert res.max() < 0.002  # mm quantisation only
    counts = np.bincount(which[which >= 0], minlength=len(LAYOUT))
    assert (counts > 0).all()  # the cone behind the car too
    assert (which == -1).sum() > 5000
    # the ground is seen out to where the Lambertian grazing limit of asphalt cuts it off, not to 120 m
    ground_r = scan.range[hit][which == -1] * 1e-3
    assert 5.0 < ground_r.max() < 40.0


def test_tilted_and_turned_mounting_is_honoured() -> None:
    rot = rpy_matrix(math.radians(1.5), math.radians(-4.0), math.radians(25.0))
    xyz = np.array([0.8, 0.3, 0.1])
    base = make_sim()
    sim = LidarSim(replace(base.config, mount_rotation=rot, mount_xyz=xyz), LAYOUT, COLOURS, seed=1)
    scan, pts = decode(sim, sim.sweep(0, lambda t: STATIC))
    hit = scan.range > 0
    which, res = surface_residual(to_enu(pts, np.tile(STATIC, (1024, 1)), rot, xyz)[hit], LAYOUT, COLOURS)
    assert res.max() < 0.002 and (which >= 0).sum() > 100
    # the same points read with the untilted mounting do not fit
    _, res_wrong = surface_residual(to_enu(pts, np.tile(STATIC, (1024, 1)), np.eye(3), xyz)[hit], LAYOUT, COLOURS)
    assert np.median(res_wrong) > 0.05


@pytest.mark.parametrize("mode", ["1024x10", "2048x10"])
def test_nearest_cone_point_count_matches_angular_resolution(mode: str) -> None:
    cone = np.array([[MOUNT.xyz[0] + 5.0, 0.0]])  # 5 m straight ahead of the sensor
    sim = make_sim(mode, cones=cone, colours=[Y])
    scan, pts = decode(sim, sim.sweep(0, lambda t: (0.0, 0.0, 0.0)))
    w = sim.info.columns_per_frame
    enu = to_enu(pts, np.zeros((w, 3)))[scan.range > 0]
    which, _ = surface_residual(enu, cone, np.array([Y]))
    measured = int((which == 0).sum())
    # expected: per beam, the height where it meets the cone; columns across the cone's width at that height
    r0, r1, h = SMALL
    z_lidar = MOUNT.xyz[2] + 0.03618
    expected = 0.0
    for alt in np.deg2rad(json.loads(META.read_text())["beam_intrinsics"]["beam_altitude_angles"]):
        d = 5.0 - r0  # front face
        z = z_lidar + d * math.tan(alt) - GROUND_Z
        if 0.0 < z < h:
            rho = r0 - (r0 - r1) * z / h
            expected += 2 * math.asin(rho / 5.0) * w / (2 * math.pi)
    assert expected > 20 * w / 1024  # about 7 rings x 4 columns at 1024
    assert abs(measured - expected) < 0.15 * expected


def test_nearer_cone_hides_the_one_behind() -> None:
    x = MOUNT.xyz[0]
    cones, colours = np.array([[x + 5.0, 0.0], [x + 7.0, 0.0]]), np.array([Y, B])
    counts = []
    for keep in ([1], [0, 1]):
        sim = make_sim(cones=cones[keep], colours=colours[keep])
        scan, pts = decode(sim, sim.sweep(0, lambda t: (0.0, 0.0, 0.0)))
        which, _ = surface_residual(to_enu(pts, np.zeros((1024, 3)))[scan.range > 0], cones, colours)
        counts.append(np.bincount(which[which >= 0], minlength=2))
    alone, behind = counts
    assert alone[1] >= 10 and behind[0] >= 20
    assert behind[1] <= 2  # at most the tip above the near cone's top


def ring_profile(scan: LidarScan, pts_enu: np.ndarray, cone_xy: np.ndarray, colour: int) -> list[tuple[float, int]]:
    """(height fraction, median reflectivity) per beam that hits the cone, from top to bottom."""
    prof = []
    for u in range(scan.range.shape[0]):
        p = pts_enu[u][scan.range[u] > 0]
        refl = scan.reflectivity[u][scan.range[u] > 0]
        which, _ = surface_residual(p, cone_xy[None], np.array([colour]))
        if (which == 0).sum():
            zf = float(np.median(p[which == 0, 2]) - GROUND_Z) / shape(colour)[2]
            prof.append((zf, int(np.median(refl[which == 0]))))
    return prof


def runs(flags: list[bool]) -> int:
    return sum(1 for i, f in enumerate(flags) if f and (i == 0 or not flags[i - 1]))


def test_stripe_pattern_tells_the_colour() -> None:
    cones = np.array([[6.5, 2.0], [6.5, -2.0], [6.5, 5.0], [6.5, -5.0]])
    colours = np.array([B, Y, OR, BO])
    sim = make_sim(cones=cones, colours=colours)
    scan, pts = decode(sim, sim.sweep(0, lambda t: (0.0, 0.0, 0.0)))
    enu = to_enu(pts, np.zeros((1024, 3)))
    blue, yellow, orange, big = (ring_profile(scan, enu, cones[i], colours[i]) for i in range(4))
    assert len(blue) >= 5 and len(big) >= 8
    bright = [[v > 150 for _, v in p] for p in (blue, yellow, orange, big)]
    dark = [[v < 10 for _, v in p] for p in (blue, yellow, orange, big)]
    assert [runs(b) for b in bright] == [1, 0, 1, 2]
    assert [runs(d) for d in dark] == [0, 1, 0, 0]
    # the bands sit where the stripes are: 40-65 % of a small cone's height
    for prof, flags in ((blue, bright[0]), (yellow, dark[1])):
        assert all(0.38 < zf < 0.67 for (zf, _), f in zip(prof, flags, strict=True) if f)
    body = [int(np.median([v for (_, v), b, d in zip(p, bb, dd, strict=True) if not (b or d)]))
            for p, bb, dd in zip((blue, yellow, orange, big), bright, dark, strict=True)]
    assert body[0] < body[2] < body[1]  # blue darker than orange darker than yellow
    assert body[2] == body[3]


def test_motion_each_column_cast_from_its_own_pose() -> None:
    sim = make_sim()
    t0 = 3 * sim.period_ns
    v, yaw0, r = 20.0, 0.3, 0.4

    def pose_at(t_ns: int) -> tuple[float, float, float]:
        t = t_ns * 1e-9
        yaw = yaw0 + r * t
        return v / r * (math.sin(yaw) - math.sin(yaw0)), -v / r * (math.cos(yaw) - math.cos(yaw0)), yaw

    scan, pts = decode(sim, sim.sweep(t0, pose_at))
    poses = column_poses_linear(sim, t0, v, yaw0, r)
    assert np.hypot(*(poses[-1, :2] - poses[0, :2])) > 1.9  # the car moves 2 m during the sweep
    hit = scan.range > 0
    which, res = surface_residual(to_enu(pts, poses)[hit], LAYOUT, COLOURS)
    assert res.max() < 0.002
    assert (np.bincount(which[which >= 0], minlength=len(LAYOUT)) > 0).sum() >= 6
    # with one pose for the whole sweep the cone points miss the cones by up to metres
    wrong = to_enu(pts, np.tile(poses[0], (1024, 1)))[hit][which >= 0]
    axis_dist = np.hypot(*(wrong[:, :2] - LAYOUT[which[which >= 0]]).T)
    assert np.median(axis_dist) > 0.5


# --- clock, noise, determinism -------------------------------------------------------------------------------


def test_timestamps_follow_the_configured_clock() -> None:
    clock = SensorClock(offset_ns=12_500_000_000, drift_ppm=-30.0, ref_ns=0)
    sim = make_sim(clock=clock)
    t0 = 1000 * 10**9 + 12345  # 1000 s after the reference: -30 ms of drift
    fmt = PacketFormat(sim.info)
    ts = np.concatenate([decode_lidar_packet(p, fmt).timestamp for p in sim.sweep(t0, lambda t: STATIC)])
    t_col = t0 + np.arange(1024) * 100_000_000 // 1024
    expected = t_col + 12_500_000_000 + np.array([round(-30e-6 * t) for t in t_col])
    np.testing.assert_array_equal(ts.astype(np.int64), expected)
    assert expected[0] - t0 == 12_500_000_000 - 30_000_000
    np.testing.assert_allclose(clock.to_global(ts).astype(np.int64), t_col, atol=1)
    imu = decode_imu_packet(sim.imu_packet(t0, _Truth()))
    assert imu.sys_timestamp_ns == imu.accel_timestamp_ns == imu.gyro_timestamp_ns == expected[0]
    # from the car config: [sim.clocks] ouster_offset_s / ouster_drift_ppm (the simulator's truth)
    cfg = LidarSimConfig.from_car_config(CAR, metadata_path=META)
    assert cfg.clock.offset_ns == round(CAR.get("sim.clocks.ouster_offset_s", float) * 1e9)
    assert cfg.clock.drift_ppm == CAR.get("sim.clocks.ouster_drift_ppm", float)
    with pytest.raises(LidarSimError):
        SensorClock(offset_ns=-5 * 10**9).to_sensor(10**9)


def test_twenty_hertz_mode_halves_the_column_period() -> None:
    sim = make_sim("1024x20", clock=SensorClock(offset_ns=10**9))
    fmt = PacketFormat(sim.info)
    ts = np.concatenate([decode_lidar_packet(p, fmt).timestamp for p in sim.sweep(0, lambda t: STATIC)])
    assert sim.period_ns == 50_000_000
    np.testing.assert_array_equal(ts.astype(np.int64) - ts[0].astype(np.int64),
                                  np.arange(1024) * 50_000_000 // 1024)


def test_range_noise_and_dropout_match_the_config() -> None:
    noisy = DetectionParams(range_std_m=0.015, dropout=0.02)
    clean_scan, _ = decode(s := make_sim(), s.sweep(0, lambda t: STATIC))
    noisy_scan, _ = decode(s := make_sim(detection=noisy), s.sweep(0, lambda t: STATIC))
    a, b = clean_scan.range.astype(np.int64), noisy_scan.range.astype(np.int64)
    assert not np.any((b > 0) & (a == 0))  # noise never invents a return
    both = (a > 0) & (b > 0)
    diff = (b - a)[both] * 1e-3
    assert abs(diff.std() - 0.015) < 0.0015 and abs(diff.mean()) < 0.001
    dropped = ((a > 0) & (b == 0)).sum() / (a > 0).sum()
    assert 0.016 < dropped < 0.024


def test_deterministic_for_a_seed() -> None:
    noisy = DetectionParams(range_std_m=0.015, dropout=0.02)
    runs_ = [make_sim(detection=noisy, seed=s).sweep(0, lambda t: STATIC) for s in (3, 3, 4)]
    assert runs_[0] == runs_[1]
    assert runs_[0] != runs_[2]


# --- imu -----------------------------------------------------------------------------------------------------


class _Truth:
    def __init__(self, ax: float = 0.0, ay: float = 0.0, yaw_rate: float = 0.0) -> None:
        self.ax, self.ay, self.yaw_rate = ax, ay, yaw_rate


def test_imu_packets_give_specific_force_at_the_lever_arm() -> None:
    sim = make_sim()
    r, ax, ay = 1.2, 0.5, 3.0
    # the IMU sits at the mounting plus imu_to_sensor_transform's translation (6.253, -11.775, 7.645 mm)
    p = MOUNT.xyz + MOUNT.rotation @ np.array([6.253e-3, -11.775e-3, 7.645e-3])
    want_f = np.array([ax - r * r * p[0], ay - r * r * p[1], 9.80665])
    samples = [decode_imu_packet(sim.imu_packet(k * 10_000_000, _Truth(ax, ay, r))) for k in range(400)]
    acc = np.array([s.accel for s in samples])
    gyro = np.array([s.gyro for s in samples])
    np.testing.assert_allclose(acc.mean(0), MOUNT.rotation.T @ want_f, atol=4 * 0.02 / 20)
    np.testing.assert_allclose(gyro.mean(0), MOUNT.rotation.T @ [0, 0, r], atol=4 * 0.002 / 20)
    assert 0.015 < acc.std(0).mean() < 0.025 and 0.0015 < gyro.std(0).mean() < 0.0025


# --- live sender, bad input ----------------------------------------------------------------------------------


def test_udp_sender_delivers_on_loopback_and_refuses_other_hosts() -> None:
    sim = make_sim("512x10")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as lidar, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as imu:
        for s in (lidar, imu):
            s.bind(("127.0.0.1", 0))
            s.settimeout(2.0)
        packets = sim.sweep(0, lambda t: STATIC)[:4]
        imu_pkt = sim.imu_packet(0, _Truth())
        with UdpPacketSender("localhost", lidar.getsockname()[1], imu.getsockname()[1]) as tx:
            tx.send_lidar(packets)
            tx.send_imu(imu_pkt)
            assert tx.sent == {"lidar": 4, "imu": 1}
        assert [lidar.recv(65536) for _ in packets] == packets
        assert imu.recv(65536) == imu_pkt
    for host in ("10.0.0.5", "192.168.1.255", "example.com", "0.0.0.0"):
        with pytest.raises(LidarSimError):
            UdpPacketSender(host, 7502, 7503)


def test_bad_input_raises_module_errors() -> None:
    with pytest.raises(LidarSimError):
        make_sim(cones=LAYOUT, colours=COLOURS[:3])
    with pytest.raises(LidarModelError):
        make_sim(cones=LAYOUT[:1], colours=[9])
    sim = make_sim()
    for bad in ((float("nan"), 0.0, 0.0), (0.0, 0.0), "xyz"):
        with pytest.raises(LidarSimError):
            sim.sweep(0, lambda t, bad=bad: bad)
    cfg = LidarSimConfig.from_car_config(CAR, metadata_path=META)
    with pytest.raises(LidarModelError):
        LidarSim(replace(cfg, ground_z=1.0), LAYOUT, COLOURS)  # sensor below the road
    with pytest.raises(LidarModelError):
        DetectionParams(dropout=1.5)


def test_bench_runs(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_main(["--sweeps", "1", "--json"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["mode"] for x in lines] == ["1024x10", "2048x10"] and all(x["ms_median"] > 0 for x in lines)
