"""`fsd bench lidar`: per-scan latency of the lidar service core, packets -> cones, on one core.

Simulated OS1-64 sweeps (services.sim.lidar_sim) of the car driving the built-in trackdrive centreline are
encoded to LEGACY packets first; the timed part is the core's handling of one sweep's packets: decode,
scan assembly, clock mapping, motion correction (true states fed beforehand), ground removal, clustering, cone
check, colour and position. The baseline runs the same core on the same packets with the clustering replaced
by a scipy cKDTree single-linkage (DBSCAN with min_samples = 1) at the same radius. Odometry (kiss-icp) is
timed separately. Prints p50 / p95 in ms for 64x1024 and 64x2048 (JSON lines with --json): wall time, and the
process's CPU time of the same sweeps (`packets_to_cones_cpu_ms`; on a shared machine the wall time also counts
the time this process waited for the core).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace

import numpy as np

from schemas import Header, keys
from schemas import messages as m
from services.bench.lidar_sim import centreline_pose
from services.common.timebase import SIM_EPOCH_NS
from services.lidar.core import LidarCore
from services.lidar.odometry import OdometryParams
from services.lidar.settings import from_config
from services.runtime.carconfig import load
from services.sim.lidar_sim import LidarSim, LidarSimConfig
from services.sim.track_builtin import builtin_track

LK, TK = keys.RAW_OUSTER_LIDAR.key(), keys.TRUTH_STATE.key()


def pin_one_core() -> int | None:
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return cpu
    except (AttributeError, OSError):
        return None


def make_sweeps(mode: str, sweeps: int, speed: float) -> tuple[LidarSim, list[list[m.RawPacket]], list]:
    cfg = load()
    tr = builtin_track("trackdrive")
    sim = LidarSim(LidarSimConfig.from_car_config(cfg, lidar_mode=mode, clock_ref_ns=SIM_EPOCH_NS),
                   tr.cones_xy, tr.colours, seed=0)
    pose_rel = centreline_pose(tr.centreline, speed)

    def pose_at(t: int) -> tuple[float, float, float]:
        return pose_rel(t - SIM_EPOCH_NS)

    states, out = [], []
    for k in range(sweeps + 1):
        t0 = SIM_EPOCH_NS + k * sim.period_ns
        times = sim.column_times(t0)
        pk = sim.sweep(t0, pose_at)
        c = sim.info.columns_per_packet
        out.append([m.RawPacket(header=Header(int(times[(i + 1) * c - 1]) + 100_000), source="bench", data=p,
                                rx_time_ns=0) for i, p in enumerate(pk)])
    for t in range(SIM_EPOCH_NS - 50_000_000, SIM_EPOCH_NS + (sweeps + 2) * sim.period_ns, 5_000_000):
        x, y, th = pose_at(t)
        x2, y2, th2 = pose_at(t + 1_000_000)
        c, s = np.cos(th), np.sin(th)
        vx, vy = (c * (x2 - x) + s * (y2 - y)) * 1e3, (-s * (x2 - x) + c * (y2 - y)) * 1e3
        r = ((th2 - th + np.pi) % (2 * np.pi) - np.pi) * 1e3
        states.append(m.TruthState(header=Header(t), pose=np.array([x, y, th]), vel=np.array([vx, vy]),
                                   yaw_rate=r, accel=np.zeros(2), wheel_omega=np.zeros(4), steering=0.0,
                                   brakes=np.zeros(2), slip_angle=0.0, lap=0))
    return sim, out, states


def time_core(sim: LidarSim, sweeps: list[list[m.RawPacket]], states: list, method: str,
              odometry: bool, cpu_ms: list[float] | None = None) -> tuple[list[float], int]:
    """Wall ms per sweep (and the CPU ms into `cpu_ms`), cones in all timed sweeps."""
    cfg = load()
    s = from_config(cfg, motion="truth", odometry=OdometryParams(enabled=odometry))
    s = replace(s, pipeline=replace(s.pipeline, cluster=replace(s.pipeline.cluster, method=method)))
    core = LidarCore(s, metadata_json=sim.metadata_json())
    for st in states:
        core.handle(TK, st)
    ms, cones = [], 0
    for k, packets in enumerate(sweeps):
        t, c = time.perf_counter(), time.process_time()
        out = []
        for p in packets:
            out.extend(core.handle(LK, p))
        dt, dc = (time.perf_counter() - t) * 1e3, (time.process_time() - c) * 1e3
        if k:  # the first sweep warms caches up
            ms.append(dt)
            if cpu_ms is not None:
                cpu_ms.append(dc)
            cones += sum(len(msg.xy) for key, msg in out if key == keys.CONES.key())
    return ms, cones


def _stats(ms: list[float]) -> dict[str, float]:
    return {"p50_ms": round(float(np.percentile(ms, 50)), 2), "p95_ms": round(float(np.percentile(ms, 95)), 2)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fsd bench lidar", description=__doc__.splitlines()[0])
    p.add_argument("--sweeps", type=int, default=30, help="timed sweeps per mode")
    p.add_argument("--speed", type=float, default=15.0, help="car speed along the centreline [m/s]")
    p.add_argument("--modes", nargs="+", default=["1024x10", "2048x10"])
    p.add_argument("--json", action="store_true", help="one JSON line per mode")
    a = p.parse_args(argv)
    if a.sweeps < 2:
        p.error("--sweeps must be >= 2")
    core_id = pin_one_core()
    for mode in a.modes:
        sim, sweeps, states = make_sweeps(mode, a.sweeps, a.speed)
        cpu: list[float] = []
        grid, n_grid = time_core(sim, sweeps, states, "grid", False, cpu)
        kd, n_kd = time_core(sim, sweeps, states, "kdtree", False)
        odo, _ = time_core(sim, sweeps, states, "grid", True)
        row = {"mode": mode, "sweeps": a.sweeps, "cpu": core_id, "packets_to_cones": _stats(grid),
               "packets_to_cones_cpu_ms": _stats(cpu),
               "baseline_kdtree_clustering": _stats(kd), "with_kiss_icp_odometry": _stats(odo),
               "cones_per_scan": round(n_grid / a.sweeps, 1), "cones_per_scan_baseline": round(n_kd / a.sweeps, 1)}
        if a.json:
            print(json.dumps(row))
        else:
            print(f"{mode}: packets->cones p50 {row['packets_to_cones']['p50_ms']} ms, p95 "
                  f"{row['packets_to_cones']['p95_ms']} ms (CPU time p50 {row['packets_to_cones_cpu_ms']['p50_ms']} / "
                  f"p95 {row['packets_to_cones_cpu_ms']['p95_ms']} ms) | cKDTree baseline p50 "
                  f"{row['baseline_kdtree_clustering']['p50_ms']} / p95 {row['baseline_kdtree_clustering']['p95_ms']}"
                  f" ms | + kiss-icp p50 {row['with_kiss_icp_odometry']['p50_ms']} ms | cones/scan "
                  f"{row['cones_per_scan']} (baseline {row['cones_per_scan_baseline']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
