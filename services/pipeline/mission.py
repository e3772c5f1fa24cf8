"""`fsd eval`'s "mission" section (issue #16): how the car did its mission, from the recording's truth, and the
truth driver's run of the same track beside it ("baselines"."truth_driver").

From the recording: the truth states (fsd/truth/state) and the true cones (fsd/truth/cones) give cones hit, the
timing-line crossings and lap times, the cross-track error and the peak lateral acceleration, scored by
services/sim/score.py exactly as the fast closed loop scores itself; the control's AutonomousStatus
(fsd/control/status) says the stack drove (none: driver "truth") and counts the emergency stops (entries into
AS state 4); the mission is the status's, else the MCAP metadata's ("fsd": mission), else the track's discipline.

The track's timing lines, centreline and stop zone come from the track the metadata names (a built-in one, or a
cone CSV file that is still there). Without it they come from the true cones: a timing line at each group of big
orange cones (across the lane, crossed in the direction the car drove through it), the centreline the planner's
midline of the true cones from the car's first pose (an open one from the car's first position on), and no stop
zone ("geometry" says which).

"completed": the truth crossed the timing lines the mission's number of times (laps + 1: the start line, then each
lap's line; acceleration: start and finish) and, at its last sample, stands (speed < STANDING_MPS: the
simulator's own rule, 0.05 m/s at its 1 kHz step, seen in the truth's 200 Hz samples up to 5 ms early) inside the
stop zone (not checked when the stop zone is unknown); emergency stops are counted
beside it, not folded in (the closed loop's rule).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import cast

import numpy as np

from schemas import SchemaError, decode, keys
from schemas import messages as m
from schemas.enums import ConeColour
from services.common.record import Record
from services.sim.score import LoopResult, Score
from services.sim.track import TimingLine, Track

AS_EMERGENCY, AS_FINISHED = 4, 5  # DV_AS_State (schemas AutonomousStatus)
FIELDS = ("mission", "driver", "completed", "cones_hit", "emergency_stops", "lap_times_s", "cross_track_rmse_m",
          "peak_lat_accel_mps2")
STANDING_MPS = 0.1
PLANNED_PLOT_S = 1.0  # one planned path a second in the plot


def _decoded(records: Iterable[Record]) -> dict[str, list]:
    want = {"truth": keys.TRUTH_STATE, "cones": keys.TRUTH_CONES, "status": keys.AS_STATUS,
            "path": keys.PLANNED_PATH, "enu_ref": keys.ENU_REF, "origin": keys.TRUTH_ORIGIN,
            "slam_pose": keys.SLAM_POSE}
    out: dict[str, list] = {n: [] for n in want}
    names: dict[str, str | None] = {}
    for r in records:
        if r.key not in names:
            names[r.key] = next((n for n, s in want.items() if s.matches(r.key)), None)
        name = names[r.key]
        if name is not None:
            try:
                out[name].append(decode(r.key, r.payload))
            except SchemaError:
                continue
    for v in out.values():
        v.sort(key=lambda msg: msg.header.stamp)
    return out


def rebuild_track(metadata: dict[str, str]) -> tuple[Track | None, str]:
    """The track the recording's metadata names, with its laps; (None, why) when it cannot be rebuilt."""
    from services.common.errors import InputError
    from services.sim.cli import load_track

    spec = metadata.get("track")
    if not spec:
        return None, "the recording's metadata names no track"
    try:
        laps = int(metadata["laps"]) if metadata.get("laps") else None
        return load_track(spec, laps), ""
    except (InputError, ValueError, OSError) as e:
        return None, f"track {spec!r} cannot be rebuilt: {e}"


def _lines_from_cones(xy: np.ndarray, colour: np.ndarray, truth: list[m.TruthState]) -> list[TimingLine]:
    """A timing line at each group of big orange cones (the planner's grouping), across the car's direction of
    travel where its path passed nearest the group's centre."""
    from services.planner.core import timing_lines

    big = xy[colour == ConeColour.BIG_ORANGE]
    poses = np.array([t.pose for t in truth], float)
    lines = []
    for centre in timing_lines(xy, colour):
        near = poses[np.argmin(np.hypot(*(poses[:, :2] - centre).T))]
        group = big[np.hypot(*(big - centre).T) < 6.0]
        half = float(np.max(np.hypot(*(group - centre).T))) if len(group) else 1.5
        lines.append(TimingLine((float(centre[0]), float(centre[1])), float(near[2]), half))
    return lines


def _geometry(msgs: dict[str, list], track: Track | None, why: str) -> tuple[Score, str, object]:
    """The scorer over the true cones, its geometry's description, and the stop zone (None: unknown)."""
    true = msgs["cones"][0] if msgs["cones"] else None
    cones = np.asarray(true.xy, float).reshape(-1, 2) if true is not None else np.zeros((0, 2))
    if track is not None:
        return Score.of(track, cones if true is not None else None), f"track {track.name}", track.stop_zone
    from services.planner.boundaries import midline

    colour = np.asarray(true.colour).reshape(-1) if true is not None else np.zeros(0, int)
    first = msgs["truth"][0].pose
    centre = midline(cones, colour, first[:2], float(first[2])) if len(cones) else np.zeros((0, 2))
    closed = len(centre) > 2 and float(np.hypot(*(centre[-1] - centre[0]))) < 10.0
    if not closed:  # from the car's first position on, as the planner's path starts at the car
        centre = np.vstack([first[:2], centre])
    lines = _lines_from_cones(cones, colour, msgs["truth"]) if len(cones) else []
    return Score(cones, lines, centre, closed), f"the true cones ({why}; no stop zone)", None


def _laps(metadata: dict[str, str], track: Track | None) -> int:
    try:
        return int(metadata["laps"])
    except (KeyError, ValueError):
        return track.laps if track is not None else 1


def score_recording(records: Iterable[Record], metadata: dict[str, str] | None = None,
                    track: Track | None = None, why: str = "") -> tuple[dict | None, str, dict]:
    """(the "mission" section, "" | why there is none, numpy attachments for the plot)."""
    metadata = metadata or {}
    msgs = _decoded(records)
    if not msgs["truth"]:
        return None, "no truth state (fsd/truth/state) in the recording: not scored", {}
    score, geometry, stop_zone = _geometry(msgs, track, why)
    for ts in msgs["truth"]:
        score.add(ts.header.stamp, *(float(v) for v in ts.pose), float(ts.vel[0]), float(ts.accel[1]))
    status = cast(list[m.AutonomousStatus], msgs["status"])
    states = [s.state for s in status]
    emergencies = sum(1 for i, s in enumerate(states) if s == AS_EMERGENCY and (i == 0 or states[i - 1] != s))
    mission = next((s.mission for s in status if s.mission), "") or metadata.get("mission") or (
        track.discipline if track is not None else "")
    laps = _laps(metadata, track)
    last = msgs["truth"][-1]
    x, y = float(last.pose[0]), float(last.pose[1])
    stands = math.hypot(*(float(v) for v in last.vel)) < STANDING_MPS
    in_zone = stop_zone is None or stop_zone.contains(x, y)  # type: ignore[attr-defined]
    completed = len(score.crossings) >= laps + 1 and stands and in_zone
    span = (last.header.stamp - msgs["truth"][0].header.stamp) / 1e9
    res = score.result(mission or "unknown", "stack" if status else "truth", completed, emergencies, span, "")
    section = _summary(res)
    section.update({"laps": laps, "crossings": len(score.crossings), "stands_in_stop_zone": stands and in_zone,
                    "as_finished": AS_FINISHED in states if status else None, "geometry": geometry})
    extra = {"trace": res.trace, "cones": msgs["cones"][0] if msgs["cones"] else None,
             "paths": _planned_in_world(msgs)}
    return section, "", extra


def _summary(res: LoopResult) -> dict:
    s = res.summary()
    s.pop("perception")
    if not math.isfinite(res.cross_track_rmse_m):
        s["cross_track_rmse_m"] = None
    return s


def _planned_in_world(msgs: dict[str, list]) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """The planned paths (one per PLANNED_PLOT_S) in the truth's frame: (stamp, xy, speed). The planner plans on
    the SLAM map, whose frame is SLAM's own (anchored where SLAM first placed the car): the paths go over by the
    rigid fit of the SLAM poses onto the truth at their stamps (without SLAM poses: from the estimator's enu)."""
    paths = [p for p in cast(list[m.PlannedPath], msgs["path"]) if len(p.xy)]
    keep, last = [], -(1 << 62)
    for p in paths:
        if p.header.stamp - last >= PLANNED_PLOT_S * 1e9:
            keep.append(p)
            last = p.header.stamp
    if not keep:
        return []
    to_truth = _map_to_truth(msgs)
    return [(p.header.stamp, to_truth(np.asarray(p.xy, float)), np.asarray(p.speed, float)) for p in keep]


def _map_to_truth(msgs: dict[str, list]):  # type: ignore[no-untyped-def]
    t = np.array([ts.header.stamp for ts in msgs["truth"]], float)
    xy = np.array([ts.pose[:2] for ts in msgs["truth"]], float)
    poses = [p for p in msgs["slam_pose"] if t[0] <= p.header.stamp <= t[-1]]
    if len(poses) >= 2:
        from services.slam.geometry import rigid_fit

        ps = np.array([p.header.stamp for p in poses], float)
        src = np.array([p.pose[:2] for p in poses], float)
        r, off = rigid_fit(src, np.column_stack([np.interp(ps, t, xy[:, 0]), np.interp(ps, t, xy[:, 1])]))
        return lambda pts: pts @ r.T + off
    from services.pipeline.report import _to_estimator_frame

    ref, origin = (msgs["enu_ref"] or [None])[0], (msgs["origin"] or [None])[0]
    return lambda pts: _to_estimator_frame(pts, origin, ref)  # the estimator's enu to the truth's: the inverse


def truth_driver(track: Track | None, why: str, mission: str, metadata: dict[str, str],
                 recorded: tuple[dict, dict] | None = None) -> tuple[dict, dict]:
    """The truth driver's fast closed loop on the recording's track (its laps and seed; physics only): the same
    figures, or {"reason"} when it cannot run. `recorded`: the recording's own section when the truth driver drove
    it to the end (the same run: taken as it is, "source" says so)."""
    from services.sim.closed_loop import run_closed_loop

    if track is None:
        return {"reason": why}, {}
    if recorded is not None:
        section, extra = recorded
        return {**section, "track": track.name, "seed": int(metadata.get("seed") or 0),
                "source": "the recording (driven by the truth driver)"}, extra
    try:
        res = run_closed_loop(track, mission or track.discipline, driver="truth", laps=_laps(metadata, track),
                              seed=int(metadata.get("seed") or 0))
    except ValueError as e:
        return {"reason": str(e)}, {}
    section = _summary(res)
    section.update({"track": track.name, "seed": int(metadata.get("seed") or 0), "source": "fast closed loop"})
    return section, {"trace": res.trace}


def add_mission(report: dict, records: Iterable[Record], metadata: dict[str, str] | None,
                plots_dir: str | Path | None = None) -> None:
    """report["mission"] and report["baselines"]["truth_driver"] (or report["mission_error"]); with plots_dir,
    mission.png there (its path added to report["plots"])."""
    metadata = metadata or {}
    track, why = rebuild_track(metadata)
    section, error, extra = score_recording(records, metadata, track, why)
    if section is None:
        report["mission_error"] = error
        return
    report["mission"] = section
    same = section["driver"] == "truth" and section["completed"]
    base, base_extra = truth_driver(track, why, section["mission"], metadata, (section, extra) if same else None)
    report.setdefault("baselines", {})["truth_driver"] = base
    if plots_dir is not None:
        path = write_mission_plot(section, extra, base, base_extra, plots_dir)
        report["plots"] = [*report.get("plots", []), str(path)]


def _distance(trace: dict) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(trace["x"]), np.diff(trace["y"])))])


CONE_STYLE = {int(ConeColour.BLUE): ("tab:blue", 12), int(ConeColour.YELLOW): ("gold", 12),
              int(ConeColour.ORANGE): ("tab:orange", 10), int(ConeColour.BIG_ORANGE): ("orangered", 30)}


def write_mission_plot(section: dict, extra: dict, base: dict, base_extra: dict, out_dir: str | Path) -> Path:
    """mission.png: the driven path against the true cones and the planned line (left), the speed over the
    driven distance of the recording's driver and the truth driver (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tr, tb = extra["trace"], base_extra.get("trace")
    driver = f"{section['driver']} driver (recording)"
    fig, (ax, av) = plt.subplots(1, 2, figsize=(15, 6.5), gridspec_kw={"width_ratios": [1.3, 1]})
    cones = extra.get("cones")
    if cones is not None:
        xy, col = np.asarray(cones.xy, float).reshape(-1, 2), np.asarray(cones.colour).reshape(-1)
        for c, (colour, size) in CONE_STYLE.items():
            sel = col == c
            if sel.any():
                ax.scatter(xy[sel, 0], xy[sel, 1], s=size, color=colour, edgecolors="black", linewidths=0.3,
                           zorder=3)
    for i, (_, pxy, _) in enumerate(extra["paths"]):
        ax.plot(pxy[:, 0], pxy[:, 1], color="tab:green", lw=3.0, alpha=0.35, solid_capstyle="round",
                label="planned (1 a second)" if i == 0 else None)
    if tb is not None:
        ax.plot(tb["x"], tb["y"], color="tab:red", lw=1.0, ls="--", zorder=4, label="truth driver")
    ax.plot(tr["x"], tr["y"], color="black", lw=1.4, label=driver)
    span = np.ptp(np.column_stack([tr["x"], tr["y"]]), axis=0)
    if min(span) > 0.25 * max(span):  # a straight (acceleration) stays readable unequal
        ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m] (truth frame)")
    ax.set_ylabel("north [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{section['mission']}: {'completed' if section['completed'] else 'NOT completed'}, "
                 f"{section['cones_hit']} cones hit, {section['emergency_stops']} emergency stops")
    d = _distance(tr)
    av.plot(d, tr["vx"], color="black", lw=1.2, label=driver)
    if tb is not None:
        av.plot(_distance(tb), tb["vx"], color="tab:red", lw=1.0, ls="--", label="truth driver")
    if extra["paths"]:
        t = np.array([p[0] for p in extra["paths"]], float)
        av.plot(np.interp(t, tr["t_ns"].astype(float), d), [p[2][0] for p in extra["paths"]], "o",
                color="tab:green", ms=3, label="planned speed at the car")
    av.set_xlabel("driven distance [m]")
    av.set_ylabel("v_x [m/s]")
    av.grid(alpha=0.3)
    av.legend(loc="best", fontsize=8)
    laps = ", ".join(f"{t:.2f}" for t in section["lap_times_s"][:5]) or "-"
    base_laps = ", ".join(f"{t:.2f}" for t in base.get("lap_times_s", [])[:5]) or "-"
    av.set_title(f"speed over distance; lap times [s] {laps} (truth driver {base_laps})")
    path = out / "mission.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _laps_cell(times: list[float] | None) -> str:
    if not times:
        return "-"
    if len(times) <= 3:
        return " ".join(f"{t:.2f}" for t in times)
    return f"best {min(times):.2f} of {len(times)}"


def format_mission(report: dict) -> list[str]:
    """The printed block: the recording's driver beside the truth driver."""
    if "mission" not in report:
        return [f"mission: {report['mission_error']}"] if "mission_error" in report else []
    s, b = report["mission"], report.get("baselines", {}).get("truth_driver", {})
    rows = (("completed", "completed", lambda v: "yes" if v else "no"), ("cones hit", "cones_hit", str),
            ("emergency stops", "emergency_stops", str), ("lap times [s]", "lap_times_s", _laps_cell),
            ("cross-track RMSE [m]", "cross_track_rmse_m", lambda v: f"{v:.3f}"),
            ("peak lateral accel [m/s^2]", "peak_lat_accel_mps2", lambda v: f"{v:.2f}"))
    head = f"recorded ({s['driver']})"
    lines = [f"mission {s['mission']} ({s['laps']} laps, geometry: {s['geometry']})",
             f"{'':<28}{head:>18}{'truth driver':>18}"]
    for label, key, fmt in rows:
        cells = [("-" if d.get(key) is None else fmt(d[key])) for d in (s, b)]
        lines.append(f"{label:<28}{cells[0]:>18}{cells[1] if 'reason' not in b else '':>18}")
    if "reason" in b:
        lines.append(f"(truth driver not run: {b['reason']})")
    return lines
