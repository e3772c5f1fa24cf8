"""Unit checks of the lidar pipeline's parts: clock mapping, motion correction, ground, clustering,
calibration, and the UDP source on loopback."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest
from simdrive import simulate

from schemas import keys
from services.common.posebuffer import PoseBuffer
from services.common.timebase import SIM_EPOCH_NS
from services.lidar.calibrate import corrected_cad, detect_cones, estimate_correction, rigid_2d
from services.lidar.cluster import ClusterParams, grid_clusters, kdtree_clusters
from services.lidar.ground import GroundParams, bin_index, segment_ground
from services.lidar.motion import column_motion, relative_pose
from services.lidar.sources import UdpPacketSource
from services.lidar.timing import ClockError, ClockMap, ClockParams
from services.runtime.carconfig import load, rpy_matrix


def test_clock_map_follows_offset_and_drift_from_receive_times():
    rng = np.random.default_rng(0)
    offset, drift = 12_500_000_000, -30e-6
    cm = ClockMap(ClockParams(window_s=2.0, min_latency_ns=50_000))
    with pytest.raises(ClockError):
        _ = cm.offset_ns
    errs = []
    for k in range(3000):  # 30 s of packets every 10 ms, latency 50 us + exponential jitter (mean 1 ms)
        g = SIM_EPOCH_NS + k * 10_000_000
        s = g + offset + round(drift * (g - SIM_EPOCH_NS))
        cm.observe(g + 50_000 + int(rng.exponential(1e6)), s)
        if k > 300:
            errs.append(int(cm.to_global(np.array([s]))[0]) - g)
    # the window's minimum lags the drift by at most window * drift = 60 us; the drift moves 900 us in the run
    assert max(abs(e) for e in errs) < 70_000
    assert cm.to_global(np.array([0]))[0] == 0
    fixed = ClockMap(ClockParams(mode="fixed", offset_ns=offset, drift_ppm=-30.0, ref_ns=SIM_EPOCH_NS))
    g = SIM_EPOCH_NS + 10**10
    assert abs(int(fixed.to_global(g + offset + round(drift * 10**10))) - g) <= 1
    with pytest.raises(ClockError):
        ClockParams(mode="gps")


def test_column_motion_moves_points_into_the_reference_body_frame():
    buf = PoseBuffer(horizon_s=1.0, max_extrapolation_s=0.3)
    v, r = 10.0, 0.5
    for k in range(11):  # exact constant-twist arc every 10 ms
        t = k * 0.01
        th = r * t
        buf.add(k * 10_000_000, (v / r * np.sin(th), v / r * (1 - np.cos(th)), th), (v, 0.0, r))
    times = np.array([20_000_000, 60_000_000, 100_000_000, 130_000_000])  # the last one extrapolated
    poses = buf.poses(times)
    th = r * times / 1e9
    assert np.allclose(poses[:, 0], v / r * np.sin(th), atol=1e-3)
    assert np.allclose(poses[:, 1], v / r * (1 - np.cos(th)), atol=1e-3)
    mot = column_motion(poses, poses[2])
    # a world point seen from column 0's body frame lands on the same world point from the reference frame
    p_col0 = np.array([[5.0, 1.0, 0.2]])
    moved = mot.apply(p_col0, np.array([0]))
    c, s = np.cos(poses[0, 2]), np.sin(poses[0, 2])
    world = poses[0, :2] + np.array([c * 5.0 - s * 1.0, s * 5.0 + c * 1.0])
    rel = relative_pose(poses[2], np.array([*world, 0.0]))
    assert np.allclose(moved[0, :2], rel[:2], atol=1e-9) and moved[0, 2] == 0.2
    assert buf.poses(np.array([5_000_000_000])) is None  # too far from any state


def test_ground_removal_keeps_objects_and_drops_a_sloped_noisy_ground():
    rng = np.random.default_rng(2)
    p = GroundParams()
    xy = rng.uniform(-15, 15, (20000, 2))
    z = -0.5 + 0.02 * xy[:, 0] + rng.normal(0, 0.015, len(xy))  # 2 % slope
    obj = np.column_stack([np.full(40, 6.0), rng.uniform(-0.1, 0.1, 40)])
    obj_z = -0.5 + 0.12 + rng.uniform(0.06, 0.3, 40)  # a cone-sized object standing on the slope at x = 6
    allxy, allz = np.vstack([xy, obj]), np.concatenate([z, obj_z])
    bins = bin_index(p, np.arctan2(allxy[:, 1], allxy[:, 0]), np.hypot(*allxy.T))
    ground, grid = segment_ground(p, allz, bins, -0.5, np.zeros(2))
    assert ground[:20000].mean() > 0.995
    assert not ground[20000:].any()
    assert abs(grid.level_at(np.array([[6.0, 0.0]]))[0] - (-0.5 + 0.12)) < 0.03


def test_grid_clusters_agree_with_the_kdtree_reference():
    rng = np.random.default_rng(3)
    centres = np.array([[2.0, 0.0], [4.0, 1.0], [10.0, -3.0], [20.0, 5.0]])
    pts = np.vstack([c + rng.uniform(-0.1, 0.1, (30, 2)) for c in centres])
    lab, k, _ = grid_clusters(ClusterParams(), pts, np.zeros(2))
    ref, kr = kdtree_clusters(pts, 0.15)
    assert k == kr == 4
    for a in range(4):
        assert len(set(ref[lab == a])) == 1
    assert kdtree_clusters(np.zeros((0, 2)), 0.1)[1] == 0


def test_rigid_2d_recovers_a_transform():
    rng = np.random.default_rng(4)
    src = rng.uniform(-10, 10, (20, 2))
    a, t = 0.07, np.array([0.3, -0.2])
    dst = src @ np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]).T + t
    ang, tt = rigid_2d(src, dst)
    assert abs(ang - a) < 1e-12 and np.allclose(tt, t)


def test_calibration_finds_a_known_mounting_error():
    cfg = load()
    nominal = cfg.mounting("lidar")
    err_yaw, err_xy = np.radians(2.0), np.array([0.05, -0.04])
    true_xyz = nominal.xyz + np.array([*err_xy, 0.0])
    true_rot = rpy_matrix(0.0, 0.0, err_yaw) @ nominal.rotation
    ang = np.linspace(-2.5, 2.5, 14)
    dist = np.tile([4.0, 7.0], 7)
    layout = np.column_stack([1.35 + dist * np.cos(ang), dist * np.sin(ang)])
    st = np.zeros((4, 7))
    st[:, 0] = SIM_EPOCH_NS + np.arange(4) * 1e9
    d = simulate("1024x10", seconds=0.3, start_s=1.0, seed=7, cones=(layout, np.ones(len(layout), int)),
                 states=st, mount_xyz=true_xyz, mount_rotation=true_rot)
    dets = detect_cones(cfg, d.records)
    assert len(dets) == 3 and all(len(x) == 14 for x in dets)
    corr = estimate_correction(dets, layout, nominal.xy, nominal.yaw)
    assert abs(corr.yaw - err_yaw) < np.radians(0.15)
    assert np.allclose(corr.xy, true_xyz[:2], atol=0.02)
    assert corr.matched == 42 and corr.residual_rms_m < 0.05
    cad = corrected_cad(cfg, corr)
    assert abs(cad["cad_rpy_deg"][2] - 2.0) < 0.15
    assert np.allclose(cad["cad_xyz"][:2], [-0.35 - 0.05, 0.04], atol=0.02)  # CAD x rearwards, y right


def test_udp_source_receives_loopback_datagrams():
    src = UdpPacketSource("127.0.0.1", 0, "lidar", poll_s=0.05)
    got, stop = [], threading.Event()
    th = threading.Thread(target=src, args=(lambda k, msg: got.append((k, msg)), stop), daemon=True)
    th.start()
    assert src.bound.wait(2.0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i in range(5):
            s.sendto(bytes([i]) * 100, ("127.0.0.1", src.port))
        deadline = threading.Event()
        for _ in range(40):
            if len(got) == 5:
                break
            deadline.wait(0.05)
    stop.set()
    th.join(2.0)
    assert not th.is_alive()
    assert [msg.data for _, msg in got] == [bytes([i]) * 100 for i in range(5)]
    assert all(k == keys.RAW_OUSTER_LIDAR.key() and msg.source.startswith("ouster:") for k, msg in got)
