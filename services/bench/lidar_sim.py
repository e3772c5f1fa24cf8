"""`fsd bench lidar_sim`: time of one simulated OS1-64 sweep (ray casting, noise, LEGACY packet encoding).

The car drives the built-in trackdrive layout's centreline at a constant speed; every sweep starts where the
last ended, so the cone culling sees a realistic neighbourhood. Prints ms per sweep (median and p90) for the
64x1024 and 64x2048 modes and the resulting scans/s on one core.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from services.sim.lidar_sim import NS_PER_S, LidarSim, LidarSimConfig
from services.sim.track_builtin import builtin_track


def centreline_pose(centreline: np.ndarray, speed: float):
    """pose_at(t_ns) driving the closed centreline at `speed` m/s from its first point."""
    pts = np.vstack([centreline, centreline[:1]])
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s_at = np.concatenate([[0.0], np.cumsum(seg)])
    heading = np.arctan2(*np.diff(pts, axis=0).T[::-1])

    def pose_at(t_ns: int) -> tuple[float, float, float]:
        s = (speed * t_ns / NS_PER_S) % s_at[-1]
        i = min(int(np.searchsorted(s_at, s, side="right")) - 1, len(seg) - 1)
        f = (s - s_at[i]) / seg[i]
        p = pts[i] + f * (pts[i + 1] - pts[i])
        return float(p[0]), float(p[1]), float(heading[i])

    return pose_at


def time_mode(mode: str, sweeps: int, speed: float, track: str) -> dict[str, float]:
    tr = builtin_track(track)
    sim = LidarSim(LidarSimConfig.from_car_config(lidar_mode=mode), tr.cones_xy, tr.colours, seed=0)
    pose_at = centreline_pose(tr.centreline, speed)
    sim.sweep(0, pose_at)  # warm-up
    ms = []
    for k in range(1, sweeps + 1):
        t = time.perf_counter()
        sim.sweep(k * sim.period_ns, pose_at)
        ms.append((time.perf_counter() - t) * 1e3)
    med = float(np.median(ms))
    p90 = float(np.percentile(ms, 90))
    return {"mode": mode, "sweeps": sweeps, "ms_median": round(med, 2), "ms_p90": round(p90, 2),
            "scans_per_s": round(1e3 / med, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fsd bench lidar_sim", description=__doc__.splitlines()[0])
    p.add_argument("--sweeps", type=int, default=20, help="timed sweeps per mode")
    p.add_argument("--speed", type=float, default=15.0, help="car speed along the centreline [m/s]")
    p.add_argument("--track", default="trackdrive", help="built-in track name")
    p.add_argument("--json", action="store_true", help="print one JSON line per mode")
    a = p.parse_args(argv)
    if a.sweeps < 1:
        p.error("--sweeps must be >= 1")
    for mode in ("1024x10", "2048x10"):
        r = time_mode(mode, a.sweeps, a.speed, a.track)
        if a.json:
            print(json.dumps(r))
        else:
            print(f"64x{mode.split('x')[0]}: {r['ms_median']:.1f} ms per sweep (p90 {r['ms_p90']:.1f} ms), "
                  f"{r['scans_per_s']:.1f} scans/s over {r['sweeps']} sweeps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
