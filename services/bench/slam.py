"""`fsd bench slam`: SLAM update time and accuracy over a simulated trackdrive, batch LM as the reference.

The core maps the first lap (iSAM2), freezes the map and localises for the remaining laps. Inputs are the
simulator's truth with simulated detection and state noise (services/bench/slam_drive.py). Reported: update time
p50/p95/max over all scans and per lap (flat across laps 2..N in localisation), map/pose accuracy against the
truth, and a batch Levenberg-Marquardt solve of the same mapping graph (its time: what one update would cost
if the graph were re-solved in batch; its map: the reference the incremental solution should equal).

`--pipeline RECORDING` (issue #15): the update time on a real pipeline's scans instead: the recording is completed
offline as `fsd eval` does (services/pipeline/offline.py: gateway, ins, estimator, lidar where their outputs are
missing; SLAM's own outputs are dropped and SLAM re-run), each handle that publishes a pose timed (wall and this
thread's CPU time, the latter less disturbed by other jobs on a shared machine), with the work per scan (iSAM2
updates, forced relinearisations, marginal covariances: services/slam/graph.py `work`) and `fsd eval`'s SLAM
figures. The synthetic drive's p95 is mostly localisation (9 of 10 laps); one autocross lap is all mapping.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections import Counter

import numpy as np

from schemas import decode, encode, keys
from schemas.messages import ConeMap
from services.bench.slam_drive import DriveNoise, run_core, simulate
from services.common.record import Record
from services.sim.track_builtin import builtin_track
from services.slam.config import SlamConfig
from services.slam.core import SlamCore
from services.slam.eval import evaluate_slam, pose_rmse
from services.slam.graph import landmarks_of


def bench(laps: int, seed: int, freeze: bool = True) -> dict:
    t0 = time.perf_counter()
    drive = simulate(builtin_track("trackdrive"), laps, DriveNoise(seed=seed))
    sim_s = time.perf_counter() - t0
    core = SlamCore(SlamConfig(freeze_after_laps=1 if freeze else 0))
    run = run_core(core, drive)
    final = core.current_map() if core.localiser is not None else core.mapper.freeze()
    truth = (drive.cones_xy, drive.cones_colour)
    rep = evaluate_slam(final, truth, run.poses, drive.true_poses, run.update_s, drive.true_sightings)
    ms = run.update_s * 1e3
    per_lap = []
    for lap in range(int(drive.scan_laps.max()) + 1):
        sel = drive.scan_laps == lap
        if sel.any():
            per_lap.append({"lap": lap, "scans": int(sel.sum()), "mean_ms": round(float(ms[sel].mean()), 3),
                            "p95_ms": round(float(np.percentile(ms[sel], 95)), 3),
                            "localising": round(float(run.localising[sel].mean()), 2)})
    g = core.mapper.graph
    t0 = time.perf_counter()
    values = g.batch_solve()
    lm_s = time.perf_counter() - t0
    batch_map = ConeMap(ids=final.ids, xy=landmarks_of(values, g.n_landmarks)[final.ids], cov=final.cov,
                        colour=final.colour, sightings=final.sightings)
    batch = evaluate_slam(batch_map, truth, run.poses, drive.true_poses, [lm_s], drive.true_sightings)
    loc = [p for p in per_lap if p["lap"] >= 2]
    return {
        "laps": laps, "seed": seed, "scans": len(ms), "sim_s": round(sim_s, 2),
        "slam": rep, "per_lap": per_lap,
        "lap2_vs_last_mean_ms": [loc[0]["mean_ms"], loc[-1]["mean_ms"]] if loc else None,
        "state_pose_rmse_m": pose_rmse(drive.state_poses, drive.true_poses),
        "batch_lm": {"solve_ms": round(lm_s * 1e3, 2), "factors": g.all_factors.size(), "poses": g.n_poses,
                     "landmarks": g.n_landmarks, "map_rmse_m": batch["map_rmse_m"],
                     "max_diff_to_isam2_m": float(np.abs(batch_map.xy - final.xy).max()) if len(final.xy) else 0.0},
        "events": dict(core.mapper.events), "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
    }


def _percentiles(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds, float) * 1e3
    if not len(ms):
        return {"p50": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"p50": round(float(np.percentile(ms, 50)), 3), "p95": round(float(np.percentile(ms, 95)), 3),
            "max": round(float(ms.max()), 3)}


def pipeline_bench(recording: str, overrides: dict | None = None) -> dict:
    """SLAM over a recording's own scans, as `fsd eval` runs it (module doc)."""
    from services import registry
    from services.pipeline import offline, report
    from services.recorder import mcap_io
    from services.runtime import harness
    from services.runtime.carconfig import load

    config = load(None, overrides or {})
    own = (keys.SLAM_POSE, keys.SLAM_MAP)
    records = [r for r in mcap_io.read_records(recording) if not any(s.matches(r.key) for s in own)]
    done = offline.run_pipeline(records, config, services=[s for s in offline.SERVICES if s != "slam"])
    core, _ = registry.build("slam", config)
    assert isinstance(core, SlamCore)
    wall: list[float] = []
    cpu: list[float] = []
    work: Counter[str] = Counter()
    most: Counter[str] = Counter()
    last: Counter[str] = Counter()
    pose_key = keys.SLAM_POSE.key()
    outputs = []
    for rec in harness.ordered_inputs(core, done.records):
        msg = decode(rec.key, rec.payload)
        t0, c0 = time.perf_counter(), time.thread_time()
        out = core.handle_safely(rec.key, msg)
        t1, c1 = time.perf_counter(), time.thread_time()
        outputs.extend((k, m) for k, m in out)
        if any(k == pose_key for k, _ in out):
            wall.append(t1 - t0)
            cpu.append(c1 - c0)
            now = Counter(getattr(core.mapper.graph, "work", {})) if core.mapper is not None else last
            for k, v in (now - last).items():
                most[k] = max(most[k], v)
            work, last = work + (now - last), now
    outputs.extend(core.close())
    recs = done.records + [Record(k, encode(m, k), m.header.stamp, m.header.stamp, 0) for k, m in outputs]
    slam = report.slam_section(report._decoded(recs), wall)
    return {"recording": recording, "scans": len(wall), "update_ms": _percentiles(wall),
            "update_cpu_ms": _percentiles(cpu), "work_total": dict(work), "work_max_per_scan": dict(most),
            "counts": {k: int(v) for k, v in core.counts.items()}, "slam": slam,
            "machine": f"{platform.machine()} {platform.processor() or ''}".strip()}


def print_pipeline(r: dict) -> None:
    print(f"SLAM on the pipeline's scans: {r['recording']}, {r['scans']} scans ({r['machine']})")
    print(f"{'':28}{'p50':>9}{'p95':>9}{'max':>9}")
    for label, key in (("update [ms] wall", "update_ms"), ("update [ms] thread CPU", "update_cpu_ms")):
        u = r[key]
        print(f"{label:28}{u['p50']:>9.3f}{u['p95']:>9.3f}{u['max']:>9.3f}")
    print(f"work per scan, max: {r['work_max_per_scan']}; total: {r['work_total']}")
    s = r["slam"] or {}
    print(f"map rmse {s.get('map_rmse_m')} m, landmarks {s.get('landmarks')} matched {s.get('landmarks_matched')} "
          f"missed {s.get('landmarks_missed')} false {s.get('landmarks_false')}, pose rmse {s.get('pose_rmse_m')} m, "
          f"poses {s.get('poses')}")


def print_table(r: dict) -> None:
    s, b = r["slam"], r["batch_lm"]
    print(f"SLAM bench: trackdrive, {r['laps']} laps, {r['scans']} scans, seed {r['seed']} ({r['machine']})")
    print(f"{'':28}{'p50':>9}{'p95':>9}{'max':>9}")
    u = s["update_ms"]
    print(f"{'update [ms], all scans':28}{u['p50']:>9.3f}{u['p95']:>9.3f}{u['max']:>9.3f}")
    print(f"{'lap':>4}{'scans':>7}{'mean ms':>10}{'p95 ms':>9}{'localising':>12}")
    for p in r["per_lap"]:
        print(f"{p['lap']:>4}{p['scans']:>7}{p['mean_ms']:>10.3f}{p['p95_ms']:>9.3f}{p['localising']:>12.2f}")
    print(f"map rmse {s['map_rmse_m']:.3f} m (unaligned {s['map_rmse_unaligned_m']:.3f}), landmarks "
          f"{s['landmarks']} matched {s['landmarks_matched']} missed {s['landmarks_missed']} false "
          f"{s['landmarks_false']} colour errors {s['colour_errors']}")
    print(f"pose rmse {s['pose_rmse_m']:.3f} m (unaligned {s['pose_rmse_unaligned_m']:.3f}); state input "
          f"{r['state_pose_rmse_m']:.3f} m")
    print(f"batch LM of the mapping graph ({b['poses']} poses, {b['landmarks']} landmarks, {b['factors']} factors):")
    print(f"  {b['solve_ms']:.1f} ms, map rmse {b['map_rmse_m']:.3f} m, max |LM - iSAM2| "
          f"{b['max_diff_to_isam2_m']:.4f} m")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fsd bench slam", description=__doc__.splitlines()[0])
    ap.add_argument("--laps", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-freeze", action="store_true", help="keep mapping every lap (iSAM2 cost grows)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--pipeline", metavar="RECORDING", help="time SLAM on this recording's own scans (module doc)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="car-config override for --pipeline, VALUE as JSON where it parses")
    args = ap.parse_args(argv)
    if args.pipeline:
        from services.runtime.carconfig import parse_set

        r = pipeline_bench(args.pipeline, parse_set(args.set))
        if args.json:
            print(json.dumps(r))
        else:
            print_pipeline(r)
        return 0
    if args.laps < 1:
        print("fsd bench slam: --laps must be >= 1", file=sys.stderr)
        return 2
    r = bench(args.laps, args.seed, freeze=not args.no_freeze)
    if args.json:
        print(json.dumps(r))
    else:
        print_table(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
