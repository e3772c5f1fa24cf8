"""A simulated run as the estimator sees it, in memory: `fsd sim` (no LiDAR) -> the gateway and ins drivers
(harness.drive) -> their typed messages, plus the simulator's truth and origin. Also usable from the command
line for figures on longer runs: python -m tests.estimator.simrun --track trackdrive [--laps N] [--fault ...]."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass

from schemas import keys
from services.gateway.service import build as build_gateway
from services.ins.service import build as build_ins
from services.recorder.mcap_io import Record
from services.runtime import carconfig, harness
from services.runtime.carconfig import CarConfig
from services.sim.engine import SimEngine
from services.sim.engine import to_records as sim_records
from services.sim.faults import FaultPlan
from services.sim.track_builtin import builtin_track


@dataclass
class SimRun:
    records: list[Record]  # truth, truth origin, and the drivers' outputs (log_time = delivery time)
    epoch_ns: int  # simulation time 0 on the global base (fault times count from here)


def simulate(track: str = "autocross", laps: int | None = None, faults: tuple[str, ...] = (), seed: int = 0,
             config: CarConfig | None = None) -> SimRun:
    config = config or carconfig.load()
    tr = builtin_track(track)
    if laps is not None:
        tr.laps = laps
    engine = SimEngine(config, tr, seed=seed, lidar=False, faults=FaultPlan.parse(list(faults), seed))
    raw = list(sim_records(engine))
    out = [r for r in raw if keys.TRUTH_STATE.matches(r.key) or keys.TRUTH_ORIGIN.matches(r.key)]
    for build in (build_gateway, build_ins):
        core, _ = build(config)
        out.extend(harness.drive(core, raw))
    return SimRun(out, engine.epoch_ns)


def main() -> None:
    from services.estimator.eval import evaluate, format_table, public

    ap = argparse.ArgumentParser()
    ap.add_argument("--track", default="trackdrive")
    ap.add_argument("--laps", type=int)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fault", action="append", default=[])
    ap.add_argument("--json")
    a = ap.parse_args()
    t0 = time.monotonic()
    run = simulate(a.track, a.laps, tuple(a.fault), a.seed)
    rep = evaluate(run.records)
    print(format_table(rep))
    print(f"({time.monotonic() - t0:.0f} s)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(public(rep), f, indent=1)


if __name__ == "__main__":
    main()
