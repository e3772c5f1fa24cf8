"""`fsd eval` of the whole stack: complete the recording (services.pipeline.offline), then score each part.

Sections: "estimator" and "baselines" (services.estimator.eval.evaluate), "lidar" when the recording has
detections and true cones (services.lidar.lidar_eval), "slam" when it has SLAM output and truth
(services.slam.eval), and "pipeline" (what ran, per service counts). SLAM poses and the true cones are
compared in the estimator's enu frame, the truth carried over as in the estimator's evaluation; update times
are measured around each SlamCore.handle of a detection when the pipeline ran SLAM, else taken from the
recorded SLAM health (p50 of the per-second p50s, p99 worst of the per-second p99s), else null.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from schemas import SchemaError, decode, keys
from schemas.messages import ConeMap, EnuReference
from services.common.geodesy import EnuFrame
from services.estimator.eval import EvalError, evaluate, format_table, public, truth_track
from services.pipeline.offline import Completion, Progress, run_pipeline
from services.recorder.mcap_io import Record
from services.runtime.carconfig import CarConfig

__all__ = ["EvalError", "format_report", "full_report", "public", "slam_section"]

_WANTED = {"slam_map": keys.SLAM_MAP, "slam_pose": keys.SLAM_POSE, "truth": keys.TRUTH_STATE,
           "truth_cones": keys.TRUTH_CONES, "truth_origin": keys.TRUTH_ORIGIN, "enu_ref": keys.ENU_REF,
           "cones": keys.CONES}


def _decoded(records: Iterable[Record]) -> dict[str, list]:
    """The messages the lidar and slam sections need, by name, in list order (undecodable skipped)."""
    out: dict[str, list] = {n: [] for n in _WANTED}
    slam_health = keys.HEALTH.key(service="slam")
    out["slam_health"] = []
    names: dict[str, str | None] = {}
    for r in records:
        name = names.get(r.key, "")
        if name == "":
            name = names[r.key] = "slam_health" if r.key == slam_health else next(
                (n for n, s in _WANTED.items() if s.matches(r.key)), None)
        if name is None:
            continue
        try:
            out[name].append(decode(r.key, r.payload))
        except SchemaError:
            continue
    return out


def _to_estimator_frame(xy: np.ndarray, ref: EnuReference | None, origin: EnuReference | None) -> np.ndarray:
    """Points of the simulator's world frame in the estimator's enu frame (unchanged without both origins)."""
    if ref is None or origin is None or not len(xy):
        return xy
    world, est = EnuFrame(origin.lat, origin.lon, origin.alt), EnuFrame(ref.lat, ref.lon, ref.alt)
    p = np.column_stack([xy, np.zeros(len(xy))])
    return est.ecef_to_enu(world.enu_to_ecef(p))[:, :2]


def _finite(v):
    """NaN / inf -> None, recursively (JSON has no NaN)."""
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _health_update_ms(health: list) -> dict | None:
    p50 = [h.latency_p50_ms for h in health if math.isfinite(h.latency_p50_ms)]
    p99 = [h.latency_p99_ms for h in health if math.isfinite(h.latency_p99_ms)]
    if not p50:
        return None
    return {"p50": round(float(np.median(p50)), 3), "p95": None, "max": None,
            "p99": round(float(max(p99)), 3) if p99 else None, "source": "health"}


def slam_section(msgs: dict[str, list], update_s: list[float] | None) -> dict | None:
    """{"slam": ...} figures of the last SLAM_MAP and the SLAM_POSEs against truth; None without them."""
    from services.slam.eval import evaluate_slam

    if not msgs["slam_map"] or not msgs["truth_cones"] or not msgs["truth"]:
        return None
    ref = (msgs["enu_ref"] or [None])[0]
    origin = (msgs["truth_origin"] or [None])[0]
    truth = truth_track(msgs["truth"], ref, origin)
    cone_map: ConeMap = max(enumerate(msgs["slam_map"]), key=lambda im: (im[1].header.stamp, im[0]))[1]
    true = msgs["truth_cones"][0]
    true_xy = _to_estimator_frame(np.asarray(true.xy, float), ref, origin)
    poses = sorted(msgs["slam_pose"], key=lambda p: p.header.stamp)
    t = np.array([p.header.stamp for p in poses], dtype=np.int64)
    inside, tr = truth.at(t)
    est = np.array([p.pose for p in poses], float).reshape(-1, 3)[inside]
    true_poses = np.column_stack([tr["x"], tr["y"], tr["theta"]])
    fig = evaluate_slam(cone_map, (true_xy, true.colour), est, true_poses, update_s or [])
    if update_s:
        fig["update_ms"]["source"] = "pipeline"
    else:
        fig["update_ms"] = _health_update_ms(msgs["slam_health"]) or {"p50": None, "p95": None, "max": None}
    fig["poses"] = len(est)
    fig["map_stamp_s"] = round((cone_map.header.stamp - int(truth.stamps[0])) / 1e9, 3)
    return _finite(fig)


def full_report(records: Iterable[Record], config: CarConfig | None = None, plots_dir: str | Path | None = None,
                settle_s: float = 2.0, smoother: bool = True, progress: Progress | None = None) -> dict:
    """Every section for one recording (module doc); EvalError when there is no truth or no estimate.

    With plots_dir, the estimator's plots are written there (paths under "plots"); the report then also holds
    numpy attachments ("_series", ...): `public(report)` is the JSON-ready part."""
    from services.estimator.service import build_core
    from services.runtime import carconfig

    config = config if config is not None else carconfig.load()
    comp: Completion = run_pipeline(records, config, progress=progress)
    report = evaluate(comp.records, core=build_core(config), settle_s=settle_s, smoother=smoother,
                      keep_series=plots_dir is not None)
    if comp.ran("estimator"):
        report["source"] = "pipeline"
    msgs = _decoded(comp.records)
    if msgs["cones"] and msgs["truth_cones"]:
        from services.lidar.lidar_eval import evaluate_lidar

        report.update(_finite(evaluate_lidar(comp.records, sensor_xy=config.mounting("lidar").xy)))
    slam_res = comp.stages.get("slam")
    slam = slam_section(msgs, slam_res.handle_s if slam_res is not None and slam_res.ran else None)
    if slam is not None:
        report["slam"] = slam
    report["pipeline"] = comp.summary()
    if plots_dir is not None:
        from services.estimator.eval_plots import write_plots

        report["plots"] = [str(p) for p in write_plots(report, plots_dir)]
    return report


def _cell(v: object, fmt: str = ".3f") -> str:
    return "-" if v is None else format(v, fmt) if isinstance(v, float) else str(v)


def _lidar_table(li: dict) -> list[str]:
    bins = list(li["recall_by_range"])
    lines = [f"LiDAR cones ({li['scans']} scans)", f"{'range [m]':<22}" + "".join(f"{b:>9}" for b in bins)]
    for label, row in (("recall", li["recall_by_range"]), ("colour accuracy", li["colour_accuracy_by_range"])):
        lines.append(f"{label:<22}" + "".join(f"{_cell(row[b]):>9}" for b in bins))
    lines.append(f"{'true cones':<22}" + "".join(f"{li['true_cones_by_range'][b]:>9}" for b in bins))
    pe, lat = li["position_error_m"], li["latency_ms"]
    lines.append(f"precision (< 30 m) {_cell(li['precision'])}, position error median {_cell(pe['median'])} m "
                 f"p95 {_cell(pe['p95'])} m, latency p50 {_cell(lat['p50'], '.1f')} ms p95 "
                 f"{_cell(lat['p95'], '.1f')} ms")
    return lines


def _slam_table(s: dict) -> list[str]:
    u = s["update_ms"]
    return [f"SLAM ({s['poses']} poses, map of {s['landmarks']} landmarks)",
            f"map RMSE {_cell(s['map_rmse_m'])} m (unaligned {_cell(s['map_rmse_unaligned_m'])}), matched "
            f"{s['landmarks_matched']}, missed {s['landmarks_missed']}, false {s['landmarks_false']}, colour "
            f"errors {s['colour_errors']}",
            f"pose RMSE {_cell(s['pose_rmse_m'])} m (unaligned {_cell(s['pose_rmse_unaligned_m'])})",
            f"update [ms] p50 {_cell(u.get('p50'))} p95 {_cell(u.get('p95'))} max {_cell(u.get('max'))}"
            + (f" ({u['source']})" if "source" in u else "")]


def _pipeline_lines(p: dict) -> list[str]:
    lines = ["pipeline"]
    for name, st in p.items():
        if st["ran"]:
            lines.append(f"  {name:<10} ran: {st['inputs']} in, {sum(st['outputs'].values())} out, "
                         f"{st['counts'].get('rejected', 0)} rejected, {st['wall_s']:.2f} s")
        else:
            lines.append(f"  {name:<10} not run: {st['reason']}")
    return lines


def format_report(report: dict) -> str:
    """The estimator table (estimator's format_table), then short LiDAR, SLAM and pipeline tables."""
    parts = [format_table(report)]
    if "lidar" in report:
        parts.append("\n".join(_lidar_table(report["lidar"])))
    if "slam" in report:
        parts.append("\n".join(_slam_table(report["slam"])))
    if "pipeline" in report:
        parts.append("\n".join(_pipeline_lines(report["pipeline"])))
    return "\n\n".join(parts)
