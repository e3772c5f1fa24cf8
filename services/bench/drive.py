"""`fsd bench drive`: the planner's and the control's cycle times while they drive each discipline.

The fast closed loop (`services.sim.closed_loop.run_closed_loop`, ideal perception: the truth as state and the
cones in view as the map) on each built-in track, with the planner's `handle` and the control's `tick` timed
(the thread's CPU time around each call, `time.thread_time`: what the call costs on one core, whatever else the
machine runs; the wall time would add the waits of a busy machine). A planner cycle is a `handle` that
published a path (every `plan_period_s`); the other `handle` calls (states, map, poses) are listed apart. Target
(issue #16): p95 <= 5 ms each on one core.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from services.sim.cli import load_track
from services.sim.closed_loop import driving_cores, run_closed_loop

MISSIONS = ("acceleration", "skidpad", "autocross", "trackdrive")


def _timed(fn: Callable[..., Any], cycles: list[float], other: list[float] | None = None) -> Callable[..., Any]:
    def call(*args: Any) -> Any:
        t0 = time.thread_time()
        out = fn(*args)
        dt = time.thread_time() - t0
        (cycles if other is None or out else other).append(dt)
        return out

    return call


def _stats(ms: list[float]) -> dict[str, float]:
    if not ms:
        return {"n": 0}
    a = np.asarray(ms) * 1e3
    p50, p95 = (round(float(np.percentile(a, q)), 3) for q in (50, 95))
    return {"n": len(a), "p50_ms": p50, "p95_ms": p95, "max_ms": round(float(a.max()), 3)}


def run(mission: str, laps: int | None = None) -> dict:
    track = load_track(mission, laps)
    planner, control = driving_cores(mission, track.laps)
    plans: list[float] = []
    inputs: list[float] = []
    ticks: list[float] = []
    planner.handle = _timed(planner.handle, plans, inputs)  # type: ignore[method-assign]
    control.tick = _timed(control.tick, ticks)  # type: ignore[method-assign]
    t0, c0 = time.perf_counter(), time.process_time()
    res = run_closed_loop(track, mission, "stack", cores=(planner, control))
    return {"mission": mission, "completed": res.completed, "sim_s": round(res.time_s, 2),
            "wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(time.process_time() - c0, 2),
            "planner_cycle": _stats(plans), "planner_inputs": _stats(inputs), "control_tick": _stats(ticks)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fsd bench drive", description=__doc__.splitlines()[0])
    ap.add_argument("--mission", action="append", choices=MISSIONS, help="repeatable (default: all four)")
    ap.add_argument("--laps", type=int, help="laps of a closed track (default: the discipline's)")
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'mission':<13} {'done':>4} {'sim s':>6} {'cpu s':>6}  {'planner p50/p95/max ms':>24}  "
          f"{'control p50/p95/max ms':>24}  {'planner inputs p95':>18}")
    for mission in args.mission or MISSIONS:
        r = run(mission, args.laps)
        rows.append(r)
        pc, ct, pi = r["planner_cycle"], r["control_tick"], r["planner_inputs"]
        print(f"{mission:<13} {'yes' if r['completed'] else 'NO':>4} {r['sim_s']:>6} {r['cpu_s']:>6}  "
              f"{pc['p50_ms']:>7} / {pc['p95_ms']:>6} / {pc['max_ms']:>6}  "
              f"{ct['p50_ms']:>7} / {ct['p95_ms']:>6} / {ct['max_ms']:>6}  {pi.get('p95_ms', '-'):>18}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
