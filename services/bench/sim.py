"""`fsd bench sim`: simulated seconds per wall second of `fsd sim`'s fast mode (target >= 5x without LiDAR).

Three stages on the same scenario, measured in the same run: the vehicle dynamics + driver alone (the
reference), the whole engine without the LiDAR (sensors, wire formats, records), and with the LiDAR.
"""

from __future__ import annotations

import argparse
import json
import time

from services.runtime import carconfig
from services.sim.cli import load_track
from services.sim.engine import SimEngine, to_records
from services.sim.scenario import Scenario


def _dynamics(track: str, seconds: float) -> float:
    sc = Scenario(load_track(track))
    steps = int(seconds / sc.dt)
    t0 = time.perf_counter()
    for _ in range(steps):
        if sc.step().done:
            break
    return sc.t_ns / 1e9 / (time.perf_counter() - t0)


def _engine(track: str, seconds: float, lidar: bool) -> tuple[float, int]:
    engine = SimEngine(carconfig.load(), load_track(track), lidar=lidar, t_max_s=seconds)
    t0 = time.perf_counter()
    n = sum(1 for _ in to_records(engine))
    return engine.scenario.t_ns / 1e9 / (time.perf_counter() - t0), n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fsd bench sim", description=__doc__)
    ap.add_argument("--track", default="autocross")
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per stage")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    dyn = _dynamics(args.track, args.seconds)
    no_lidar, n1 = _engine(args.track, args.seconds, lidar=False)
    with_lidar, n2 = _engine(args.track, args.seconds, lidar=True)
    res = {"track": args.track, "sim_seconds": args.seconds,
           "dynamics_only_x_realtime": round(dyn, 1),
           "engine_no_lidar_x_realtime": round(no_lidar, 2), "records_no_lidar": n1,
           "engine_with_lidar_x_realtime": round(with_lidar, 2), "records_with_lidar": n2,
           "ratio_no_lidar_to_dynamics": round(no_lidar / dyn, 3)}
    print(f"{'stage':<28}{'x real time':>12}")
    for k in ("dynamics_only_x_realtime", "engine_no_lidar_x_realtime", "engine_with_lidar_x_realtime"):
        print(f"{k:<28}{res[k]:>12}")
    print(json.dumps(res))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0
