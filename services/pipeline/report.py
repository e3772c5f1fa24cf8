"""`fsd eval` of the whole stack: complete the recording (services.pipeline.offline), then score each part.

full_report completes the recording first (stages whose outputs are missing run offline); live_report scores
the recording exactly as recorded (no stage runs, no estimator core, no smoother) and adds the services'
recorded health counts (`fsd eval --rerun` / `fsd run` put the two side by side: services.pipeline.compare).

Sections: "estimator" and "baselines" (services.estimator.eval.evaluate; with the recording's metadata also
"mission" and "baselines"."truth_driver": services.pipeline.mission), "lidar" when the recording has
detections and true cones (services.lidar.lidar_eval), "slam" when it has SLAM output and truth
(services.slam.eval), and "pipeline" (what ran, per service counts). SLAM poses and the true cones are
compared in the estimator's enu frame, the truth carried over as in the estimator's evaluation; update times
are measured around each SlamCore.handle that published a pose when the pipeline ran SLAM, else taken from the
recorded SLAM health (p50 of the per-second p50s, p99 worst of the per-second p99s), else null; "poses_per_scan"
is SLAM poses / CONES messages. A section's "counts" holds what the failure checks need: the outputs per service
and key, the IMU's time span, the estimator's output rate and the CONES messages inside the STATE span.

`exclude` (stamp intervals, the outage windows of services.pipeline.outages with their settle time): what falls
inside is left out of every section's figures and counts ("counts"."excluded_s" says how much of the IMU span).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from schemas import SchemaError, decode, keys
from schemas.codec import Header
from schemas.messages import ConeMap, EnuReference, Health
from services.common.geodesy import EnuFrame
from services.common.record import Record
from services.estimator.eval import EvalError, evaluate, format_table, truth_track
from services.estimator.eval import public as _public
from services.pipeline import outages
from services.pipeline.offline import SERVICES, STAGES, Completion, Progress, StageResult, run_pipeline
from services.runtime.carconfig import CarConfig

__all__ = ["EvalError", "format_report", "full_report", "health_counts", "live_report", "public", "slam_section"]

LIVE_REASON = "live: scored as recorded"
# health counters that name a problem (exact names, or prefixes ending in "." / "_"); the rest (received,
# published, in.*, out.*, unpublished.* CAN streams without an output, SLAM's detections beyond its range, ...)
# are bookkeeping
PROBLEM_COUNTS = ("rejected.", "dropped_", "undecodable", "late", "handler_errors", "invalid_output",
                  "motion_uncorrected", "unsynced", "duplicate", "seq_gaps", "seq_repeats",
                  "vn_errors", "gnss_time_invalid", "time_jump_resets", "ticks_skipped", "enu_ref_changed",
                  "enu_ref_conflict", "command.send_failed")
NOT_PROBLEMS = ("dropped_detections",)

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


def _cpu_ms(cpu_s: list[float] | None, health: list) -> dict:
    """The SLAM core's CPU time per update [ms]: offline from the re-run's handles, live from the node's last
    health message (its window holds the last 4096 updates: a whole run up to ~7 minutes of scans)."""
    if cpu_s:
        a = np.asarray(cpu_s) * 1e3
        return {"p50": round(float(np.percentile(a, 50)), 4), "p99": round(float(np.percentile(a, 99)), 4)}
    last = next((h.details for h in reversed(health) if "handle_cpu.p50_ms" in h.details), None)
    if last is None:
        return {"p50": None, "p99": None}
    return {"p50": last["handle_cpu.p50_ms"], "p99": last["handle_cpu.p99_ms"]}


def slam_section(msgs: dict[str, list], update_s: list[float] | None,
                 update_cpu_s: list[float] | None = None) -> dict | None:
    """{"slam": ...} figures of the last SLAM_MAP and the SLAM_POSEs against truth; None without them."""
    from services.slam.eval import evaluate_slam, pose_rmse

    if not (msgs["slam_map"] or msgs["slam_pose"]) or not msgs["truth_cones"] or not msgs["truth"]:
        return None
    ref = (msgs["enu_ref"] or [None])[0]  # the map's frame: the run's origin (fixed: ENU_REF is latched)
    origin = (msgs["truth_origin"] or [None])[0]
    truth = truth_track(msgs["truth"], msgs["enu_ref"], origin)  # each pose in the frame of its time
    no_map = not msgs["slam_map"]
    cone_map: ConeMap = _empty_map() if no_map else max(
        enumerate(msgs["slam_map"]), key=lambda im: (im[1].header.stamp, im[0]))[1]
    true = msgs["truth_cones"][0]
    true_xy = _to_estimator_frame(np.asarray(true.xy, float), ref, origin)
    poses = sorted(msgs["slam_pose"], key=lambda p: p.header.stamp)
    t = np.array([p.header.stamp for p in poses], dtype=np.int64)
    inside, tr = truth.at(t)
    est = np.array([p.pose for p in poses], float).reshape(-1, 3)[inside]
    true_poses = np.column_stack([tr["x"], tr["y"], tr["theta"]])
    fig = evaluate_slam(cone_map, (true_xy, true.colour), est, true_poses, update_s or [])
    if update_s:
        fig["update_ms"]["p99"] = round(float(np.percentile(np.asarray(update_s) * 1e3, 99)), 3)
        fig["update_ms"]["source"] = "pipeline"
    else:
        fig["update_ms"] = _health_update_ms(msgs["slam_health"]) or {"p50": None, "p95": None, "max": None}
    fig["update_cpu_ms"] = _cpu_ms(update_cpu_s, msgs["slam_health"])
    fig["poses"] = len(est)
    fig["poses_per_scan"] = len(msgs["slam_pose"]) / len(msgs["cones"]) if msgs["cones"] else None
    if no_map:  # poses only: no map figures; the pose RMSE after the best rigid fit of the trajectory
        for k in ("map_rmse_m", "map_rmse_unaligned_m", "landmarks_matched", "landmarks_missed", "landmarks_false",
                  "colour_errors"):
            fig[k] = None
        fig["pose_rmse_m"] = pose_rmse(est, true_poses) if len(est) >= 2 else None
        fig["map_stamp_s"] = None
    else:
        fig["map_stamp_s"] = round((cone_map.header.stamp - int(truth.stamps[0])) / 1e9, 3)
    return _finite(fig)


def _empty_map() -> ConeMap:
    return ConeMap(header=Header(0), ids=np.zeros(0, "<u4"), xy=np.zeros((0, 2)), cov=np.zeros((0, 2, 2)),
                   colour=np.zeros(0, "<u1"), sightings=np.zeros(0, "<u4"))


Exclude = Sequence[tuple[int, int]]
# the derived streams whose records inside an excluded interval are left out (figures and counts)
SCORED = tuple(s for st in STAGES for s in st.outputs)


def full_report(records: Iterable[Record], config: CarConfig | None = None, plots_dir: str | Path | None = None,
                settle_s: float = 2.0, smoother: bool = True, progress: Progress | None = None,
                exclude: Exclude | None = None, metadata: dict[str, str] | None = None) -> dict:
    """Every section for one recording (module doc); EvalError when there is no truth or no estimate.

    exclude None: the outage windows of what the recording holds (a live run's outputs: the stages that run
    offline have none) are found, left out and listed under "outages". With plots_dir, the estimator's plots are
    written there (paths under "plots"); the report then also holds numpy attachments ("_series", ...):
    `public(report)` is the JSON-ready part. With `metadata` (the recording's, mcap_io.read_metadata): the
    "mission" section and the truth driver's baseline (services.pipeline.mission)."""
    from services.runtime import carconfig

    config = config if config is not None else carconfig.load()
    records = list(records)
    windows = outages.find(records) if exclude is None else None
    comp: Completion = run_pipeline(records, config, progress=progress)
    report = _score(comp, config, plots_dir, settle_s, smoother, live=False,
                    exclude=outages.exclusion(windows) if windows is not None else exclude)
    if windows is not None:
        report["outages"] = windows
    if metadata is not None:
        from services.pipeline.mission import add_mission

        add_mission(report, records, metadata, plots_dir)
    return report


def live_report(records: Iterable[Record], config: CarConfig | None = None, plots_dir: str | Path | None = None,
                settle_s: float = 2.0, exclude: Exclude = (), metadata: dict[str, str] | None = None) -> dict:
    """The recording scored exactly as recorded: the estimator's section from its STATE (none: no section,
    "estimator_error" says why), lidar from its CONES, slam from its poses and map; no core runs (so no
    smoother baseline). "pipeline" says every stage was not run; "health" holds the recorded health counts.
    EvalError only when there is no truth."""
    from services.runtime import carconfig

    config = config if config is not None else carconfig.load()
    recs = sorted(records, key=lambda r: r.stamp)  # stable, as run_pipeline orders them
    comp = Completion(recs, {s: StageResult(s, False, LIVE_REASON) for s in SERVICES})
    report = _score(comp, config, plots_dir, settle_s, smoother=False, live=True, exclude=exclude)
    report["health"] = health_counts(recs)
    report["sim_lag_max_s"], report["sim_clock"] = sim_lag(recs)
    if metadata is not None:  # as in full_report
        from services.pipeline.mission import add_mission

        add_mission(report, recs, metadata, plots_dir)
    return report


def sim_lag_max_s(records: Iterable[Record]) -> float | None:
    """How far the live simulator fell behind real time at worst (its health's lag_ms), None without it."""
    return sim_lag(records)[0]


def sim_lag(records: Iterable[Record]) -> tuple[float | None, str | None]:
    """(worst lag of the live simulator behind real time [s], the run's clock "sim" | "wall"), from the
    simulator's health; (None, None) without it."""
    key = keys.HEALTH.key(service="sim")
    lags, clock = [], None
    for r in records:
        if r.key == key:
            try:
                details = decode(r.key, r.payload).details
            except SchemaError:
                continue
            lag = details.get("lag_ms")
            if lag is not None and math.isfinite(lag):
                lags.append(lag)
            if "clock_sim" in details:
                clock = "sim" if details["clock_sim"] else "wall"
    return (round(max(lags) / 1e3, 3) if lags else None), clock


def _score(comp: Completion, config: CarConfig, plots_dir: str | Path | None, settle_s: float, smoother: bool,
           live: bool, exclude: Exclude = ()) -> dict:
    from services.estimator.service import build_core

    has_state = False
    if live:
        has_truth = False
        for r in comp.records:
            has_state = has_state or keys.STATE.matches(r.key)
            has_truth = has_truth or keys.TRUTH_STATE.matches(r.key)
        if not has_truth:
            truth_track([], None, None)  # raises EvalError: no truth
    report: dict
    if live and not has_state:
        report = {"source": "recording", "settle_s": settle_s, "estimator_error": "no fsd/state in the recording"}
    else:
        try:
            report = evaluate(comp.records, core=build_core(config), settle_s=settle_s, smoother=smoother,
                              keep_series=plots_dir is not None, exclude=exclude)
        except EvalError as e:
            if not live:
                raise
            report = {"source": "recording", "settle_s": settle_s, "estimator_error": str(e)}
    if comp.ran("estimator"):
        report["source"] = "pipeline"
    scored = outages.without(comp.records, exclude, SCORED)  # the outputs outside the excluded intervals
    msgs = _decoded(scored)
    if msgs["cones"] and msgs["truth_cones"]:
        from services.lidar.lidar_eval import evaluate_lidar

        report.update(_finite(evaluate_lidar(scored, sensor_xy=config.mounting("lidar").xy)))
    slam_res = comp.stages.get("slam")
    ran = slam_res is not None and slam_res.ran
    slam = slam_section(msgs, slam_res.handle_s if ran else None, slam_res.handle_cpu_s if ran else None)
    if slam is not None:
        report["slam"] = slam
    report["pipeline"] = comp.summary()
    report["counts"] = stream_counts(scored, config, exclude)
    if plots_dir is not None and "estimator" in report:
        from services.estimator.eval_plots import write_plots

        report["plots"] = [str(p) for p in write_plots(report, plots_dir)]
    return report


def stream_counts(records: Iterable[Record], config: CarConfig, exclude: Exclude = ()) -> dict:
    """What the failure checks need (module doc): {"outputs": {service: {key: n}}, "imu_span_s",
    "excluded_s" (of the IMU span: `exclude`, whose records the caller left out), "estimator_rate_hz", "states",
    "cones", "cones_in_state_span", "slam_poses"}."""
    from services.estimator.service import settings_from_config

    n: Counter = Counter()
    imu: list[int] = []
    state: list[int] = []
    cones: list[int] = []
    for r in records:
        n[r.key] += 1
        if keys.IMU.matches(r.key):
            imu.append(r.stamp)
        elif keys.STATE.matches(r.key):
            state.append(r.stamp)
        elif keys.CONES.matches(r.key):
            cones.append(r.stamp)
    outputs = {st.service: {k: c for k, c in sorted(n.items()) if any(s.matches(k) for s in st.outputs)}
               for st in STAGES}
    in_span = sum(1 for t in cones if min(state) <= t <= max(state)) if state else 0
    return {"outputs": outputs,
            "imu_span_s": round((max(imu) - min(imu)) / 1e9, 3) if imu else None,
            "excluded_s": round(outages.overlap_s(exclude, min(imu), max(imu)), 3) if imu else 0.0,
            "estimator_rate_hz": settings_from_config(config).output_rate_hz,
            "states": len(state), "cones": len(cones), "cones_in_state_span": in_span,
            "slam_poses": sum(c for k, c in n.items() if keys.SLAM_POSE.matches(k))}


def problem_counts(counts: dict) -> dict[str, int]:
    """The non-zero counters of a health message that name a problem (PROBLEM_COUNTS), sorted by name."""
    return {k: int(v) for k, v in sorted(counts.items())
            if v and k not in NOT_PROBLEMS
            and any(k == p or (p[-1] in "._" and k.startswith(p)) for p in PROBLEM_COUNTS)}


def health_counts(records: Iterable[Record]) -> dict[str, dict]:
    """Per service, from its recorded health (fsd/health/<service>): the last message of each process (pid)
    holds that process's counts; summed over the processes (a restarted service starts from zero).
    {service: {"processes", "problems": {counter: n}, "counts": {all counters}, "last_error"}}."""
    last: dict[tuple[str, int], Health] = {}
    for r in records:
        if not keys.HEALTH.matches(r.key):
            continue
        try:
            h = decode(r.key, r.payload)
        except SchemaError:
            continue
        prev = last.get((h.service, h.pid))
        if prev is None or h.header.stamp >= prev.header.stamp:  # health stamps: that process's wall clock
            last[(h.service, h.pid)] = h
    out: dict[str, dict] = {}
    for (service, _), h in sorted(last.items(), key=lambda kv: (kv[0][0], kv[1].header.stamp)):
        row = out.setdefault(service, {"processes": 0, "counts": Counter(), "last_error": ""})
        row["processes"] += 1
        row["counts"].update({k: int(v) for k, v in h.counts.items()})
        row["last_error"] = h.last_error or row["last_error"]
    for row in out.values():
        row["counts"] = dict(sorted(row["counts"].items()))
        row["problems"] = problem_counts(row["counts"])
    return dict(sorted(out.items()))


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
    return [f"SLAM ({s['poses']} poses, {_cell(s.get('poses_per_scan'))} per scan, map of {s['landmarks']} "
            f"landmarks)",
            f"map RMSE {_cell(s['map_rmse_m'])} m (unaligned {_cell(s['map_rmse_unaligned_m'])}), matched "
            f"{s['landmarks_matched']}, missed {s['landmarks_missed']}, false {s['landmarks_false']}, colour "
            f"errors {s['colour_errors']}",
            f"pose RMSE {_cell(s['pose_rmse_m'])} m (unaligned {_cell(s['pose_rmse_unaligned_m'])})",
            f"update [ms] p50 {_cell(u.get('p50'))} p95 {_cell(u.get('p95'))} max {_cell(u.get('max'))}"
            + (" (health: the node's receive -> publish latency)" if u.get("source") == "health" else
               f" ({u['source']})" if "source" in u else "")
            + (f"; core CPU p50 {_cell(c.get('p50'))} p99 {_cell(c.get('p99'))}"
               if (c := s.get("update_cpu_ms", {})).get("p50") is not None else "")]


def _pipeline_lines(p: dict) -> list[str]:
    lines = ["pipeline"]
    for name, st in p.items():
        if st["ran"]:
            lines.append(f"  {name:<10} ran: {st['inputs']} in, {sum(st['outputs'].values())} out, "
                         f"{st['counts'].get('rejected', 0)} rejected, {st['wall_s']:.2f} s")
        else:
            lines.append(f"  {name:<10} not run: {st['reason']}")
    return lines


def format_report(report: dict, pipeline: bool = True) -> str:
    """The estimator table (estimator's format_table), then short LiDAR, SLAM and pipeline tables."""
    parts = ["\n".join(outages.section(report["outages"]))] if report.get("outages") else []
    estimator_baselines = {k: v for k, v in report.get("baselines", {}).items() if k != "truth_driver"}
    parts += [format_table({**report, "baselines": estimator_baselines}) if "estimator" in report else
             f"estimator: no figures ({report.get('estimator_error', 'no estimate')})"]
    if "lidar" in report:
        parts.append("\n".join(_lidar_table(report["lidar"])))
    if "slam" in report:
        parts.append("\n".join(_slam_table(report["slam"])))
    if "mission" in report or "mission_error" in report:
        from services.pipeline.mission import format_mission

        parts.append("\n".join(format_mission(report)))
    if pipeline and "pipeline" in report:
        parts.append("\n".join(_pipeline_lines(report["pipeline"])))
    return "\n\n".join(parts)


def public(report: dict) -> dict:
    """The report without its numpy attachments (JSON-ready); a live/offline report: each section's too."""
    return {k: _public(v) if k in ("live", "offline") and isinstance(v, dict) else v
            for k, v in report.items() if not k.startswith("_")}
