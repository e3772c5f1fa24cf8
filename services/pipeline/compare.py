"""`fsd eval --rerun` and `fsd run`'s report: what the services published live against the same recording
re-processed offline from its raw streams, per figure, and the services that failed.

live: the recording scored as it is (services.pipeline.report.live_report: no stage runs). offline: every
derived key stripped (only fsd/raw/** and fsd/truth/** kept), then the whole pipeline (gateway, ins,
estimator, lidar, slam) run over it and scored (full_report). comparison: per figure (FIGURES) the live value,
the offline value, the relative difference (live - offline) / |offline| and whether live is worse than
offline by more than TOLERANCE of the offline value ("worse"; lower is better for errors and times, higher for
precision, recall, counts; NEES: farther from 6). failures (FAILURE checks): a service that published
nothing live where the offline run published, or much less than expected. Flags are warnings; failures make
`fsd run` and `fsd eval --rerun` exit 1.

outages (services.pipeline.outages): the windows where a service's streams stopped in the live recording (a
restart, a router outage), each named with what was lost; both sections leave those windows (and the service's
settle time after each, outages.SETTLE_S) out of every figure and count, so the comparison and the failure checks
judge the rest of the run, and the report says so.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from schemas import keys
from services.common.record import Record
from services.lidar.lidar_eval import _bin_names
from services.pipeline import outages
from services.pipeline.offline import SERVICES, Progress
from services.pipeline.report import _cell, format_report, full_report, live_report, problem_counts
from services.runtime.carconfig import CarConfig

TOLERANCE = 0.10  # live more than 10 % worse than offline: flagged
RAW_PREFIXES = ("fsd/raw/", "fsd/truth/")  # what a re-run starts from; everything else is derived
# failure checks: live output below this fraction of what is expected
DRIVER_MIN = 0.95  # gateway / ins: messages per output key, of the offline re-run's
STATES_MIN = 0.95  # estimator: STATE messages, of output_rate_hz x the IMU's time span
CONES_MIN = 0.95  # lidar: CONES messages, of the lidar scans (CONES) the offline re-run made
SLAM_POSES_MIN = 0.99  # slam: poses, of the live CONES messages inside the live STATE span (those it can pose)
NEES_TARGET = 6.0  # a consistent filter's mean NEES over 6 states
# the live simulator this far behind real time on the wall clock (--clock wall; in simulated time the stamps are
# the simulator's and lag changes nothing): the raw VN-300 and Ouster records carry host receive stamps that
# far from the sensors' own times, and the re-run orders records by stamp (offline.py), so offline the lidar
# sees its packets that much later than the states (past its pose buffer: motion_uncorrected)
LAG_WARN_S = 1.0

LOWER, HIGHER = "lower", "higher"


def _figures() -> tuple[tuple[str, str, tuple[str, ...], str | float], ...]:
    """(name, label, path in a section, better: LOWER | HIGHER | a target value)."""
    est = (("position_rmse_m", "position RMSE [m]"), ("heading_rmse_deg", "heading RMSE [deg]"),
           ("vx_rmse_mps", "v_x RMSE [m/s]"), ("vy_rmse_mps", "v_y RMSE [m/s]"),
           ("yaw_rate_rmse_dps", "yaw rate RMSE [deg/s]"))
    figs: list = [(f"estimator.{k}", f"estimator {label}", ("estimator", k), LOWER) for k, label in est]
    figs += [("estimator.nees_mean", "estimator NEES mean (6 dof)", ("estimator", "nees_mean"), NEES_TARGET),
             ("estimator.states", "estimator states", ("counts", "states"), HIGHER),
             ("lidar.scans", "lidar cone messages", ("counts", "cones"), HIGHER),
             ("lidar.precision", "lidar precision (< 30 m)", ("lidar", "precision"), HIGHER),
             ("lidar.position_error_median_m", "lidar position error median [m]",
              ("lidar", "position_error_m", "median"), LOWER),
             ("lidar.position_error_p95_m", "lidar position error p95 [m]", ("lidar", "position_error_m", "p95"),
              LOWER),
             ("lidar.recall", "lidar recall (< 30 m)", ("lidar", "recall"), HIGHER)]
    figs += [(f"lidar.recall_{b}m", f"lidar recall {b} m", ("lidar", "recall_by_range", b), HIGHER)
             for b in _bin_names()]
    figs += [("lidar.colour_accuracy", "lidar colour accuracy", ("lidar", "colour_accuracy"), HIGHER),
             ("slam.map_rmse_m", "slam map RMSE [m]", ("slam", "map_rmse_m"), LOWER),
             ("slam.landmarks_false", "slam false landmarks", ("slam", "landmarks_false"), LOWER),
             ("slam.landmarks_missed", "slam missed landmarks", ("slam", "landmarks_missed"), LOWER),
             ("slam.poses", "slam poses", ("counts", "slam_poses"), HIGHER),
             ("slam.poses_per_scan", "slam poses per scan", ("slam", "poses_per_scan"), HIGHER),
             ("slam.pose_rmse_m", "slam pose RMSE [m]", ("slam", "pose_rmse_m"), LOWER),
             ("slam.update_cpu_p50_ms", "slam update CPU p50 [ms] *", ("slam", "update_cpu_ms", "p50"), LOWER),
             ("slam.update_cpu_p99_ms", "slam update CPU p99 [ms] *", ("slam", "update_cpu_ms", "p99"), LOWER)]
    return tuple(figs)


FIGURES = _figures()


def raw_only(records: Iterable[Record]) -> list[Record]:
    """The records a re-run starts from: the raw streams and the truth (every derived key stripped)."""
    return [r for r in records if r.key.startswith(RAW_PREFIXES)]


def _get(section: dict, path: tuple[str, ...]):
    v = section
    for p in path:
        if not isinstance(v, dict) or p not in v:
            return None
        v = v[p]
    return v if isinstance(v, int | float) and not isinstance(v, bool) else None


def judge(live: float | None, offline: float | None, better: str | float,
          tolerance: float = TOLERANCE) -> tuple[float | None, bool]:
    """(relative difference (live - offline) / |offline|, live worse than offline by more than tolerance)."""
    if live is None or offline is None:
        return None, False
    rel = (live - offline) / abs(offline) if offline else (0.0 if live == offline else None)
    if better == LOWER:
        excess = live - offline
    elif better == HIGHER:
        excess = offline - live
    else:
        excess = abs(live - float(better)) - abs(offline - float(better))
    return rel, excess > tolerance * abs(offline)


def compare(live: dict, offline: dict, tolerance: float = TOLERANCE) -> dict:
    """{"tolerance", "figures": {name: {"label", "live", "offline", "rel_diff", "better", "worse"}}, "worse":
    [names]}; figures neither section has are left out."""
    figs: dict[str, dict] = {}
    for name, label, path, better in FIGURES:
        lv, ov = _get(live, path), _get(offline, path)
        if lv is None and ov is None:
            continue
        rel, worse = judge(lv, ov, better, tolerance)
        figs[name] = {"label": label, "live": lv, "offline": ov, "rel_diff": rel,
                      "better": better if isinstance(better, str) else f"near {better:g}", "worse": worse}
    warnings = []
    lag = live.get("sim_lag_max_s")
    if lag is not None and lag > LAG_WARN_S and live.get("sim_clock") != "sim":
        off = offline.get("pipeline", {}).get("lidar", {}).get("counts", {}).get("motion_uncorrected", 0)
        why = (f"offline the lidar got its packets late against the states ({off} scans motion-uncorrected): "
               f"the offline LiDAR and SLAM figures are no fair reference" if off else
               "offline figures downstream of those streams may differ for that alone")
        warnings.append(f"the live simulator fell up to {lag:.1f} s behind real time; the raw VN-300 and Ouster "
                        f"records carry host receive stamps that far off and the re-run orders by stamp, so {why}")
    return {"tolerance": tolerance, "figures": figs, "worse": [n for n, f in figs.items() if f["worse"]],
            "warnings": warnings}


def _failure(service: str, check: str, expected: float, got: int, message: str) -> dict:
    return {"service": service, "check": check, "expected": round(float(expected), 1), "got": int(got),
            "message": message}


def find_failures(live: dict, offline: dict) -> list[dict]:
    """The services that published nothing live, or much less than expected (module constants), in pipeline
    order; each {"service", "check", "expected", "got", "message"}, the message naming the service's recorded
    problem counts (health) where it has any."""
    lc, oc = live["counts"], offline["counts"]
    out: list[dict] = []
    for svc in SERVICES:
        lo, oo = lc["outputs"].get(svc, {}), oc["outputs"].get(svc, {})
        got, off = sum(lo.values()), sum(oo.values())
        found: list[dict] = []
        if got == 0 and off > 0:
            found.append(_failure(svc, "published_nothing", off, 0,
                                  f"published nothing live (the offline re-run: {off} messages)"))
        elif svc in ("gateway", "ins"):
            for key, n_off in oo.items():
                if any(s.matches(key) for s in outages.RARE):  # ENU_REF once a second: its count means nothing
                    continue
                n = lo.get(key, 0)
                if n < DRIVER_MIN * n_off:
                    found.append(_failure(svc, f"messages:{key}", DRIVER_MIN * n_off, n,
                                          f"{n} messages on {key}, the offline re-run {n_off} (expected >= "
                                          f"{_pct(DRIVER_MIN)})"))
        elif svc == "estimator":
            span = oc["imu_span_s"] or lc["imu_span_s"]
            span = max(0.0, span - lc.get("excluded_s", 0.0)) if span else span
            expected = lc["estimator_rate_hz"] * span if span else 0.0
            if lc["states"] < STATES_MIN * expected:
                found.append(_failure(svc, "states", STATES_MIN * expected, lc["states"],
                                      f"{lc['states']} states, {lc['estimator_rate_hz']:g} Hz x {span:.1f} s of IMU "
                                      f"outside the outage windows expects {expected:.0f} (>= {_pct(STATES_MIN)})"))
            if "estimator_error" in live and "estimator" in offline:
                found.append(_failure(svc, "no_estimate", 1, 0, f"no figures live: {live['estimator_error']}"))
        elif svc == "lidar":
            if lc["cones"] < CONES_MIN * oc["cones"]:
                found.append(_failure(svc, "scans", CONES_MIN * oc["cones"], lc["cones"],
                                      f"{lc['cones']} cone messages, the offline re-run made {oc['cones']} scans "
                                      f"(expected >= {_pct(CONES_MIN)})"))
        elif svc == "slam":
            n_in = lc["cones_in_state_span"]
            if lc["slam_poses"] < SLAM_POSES_MIN * n_in:
                found.append(_failure(svc, "poses", SLAM_POSES_MIN * n_in, lc["slam_poses"],
                                      f"{lc['slam_poses']} poses for {n_in} cone messages inside the estimator's "
                                      f"state span (expected >= {_pct(SLAM_POSES_MIN)})"))
            n_map = sum(c for k, c in lo.items() if keys.SLAM_MAP.matches(k))
            if got and n_map == 0 and any(keys.SLAM_MAP.matches(k) for k in oo):
                found.append(_failure(svc, "map", 1, 0, "published no map"))
        problems = live.get("health", {}).get(svc, {}).get("problems", {})
        for f in found:
            f["health"] = problems
            f["message"] = f"{svc}: {f['message']}" + (f" (health: {_counts_text(problems)})" if problems else "")
        out.extend(found)
    return out


def _pct(x: float) -> str:
    return f"{100 * x:g} %"


def _counts_text(problems: dict, limit: int = 6) -> str:
    items = sorted(problems.items(), key=lambda kv: (-kv[1], kv[0]))
    text = ", ".join(f"{k} {v}" for k, v in items[:limit])
    return text + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")


def combine(live: dict, offline: dict, tolerance: float = TOLERANCE, windows: list[dict] | None = None) -> dict:
    """{"live", "offline", "comparison", "failures", "outages"} of two scored sections (and the outage windows
    they left out)."""
    return {"live": live, "offline": offline, "comparison": compare(live, offline, tolerance),
            "failures": find_failures(live, offline), "outages": windows or []}


def rerun_report(records: Iterable[Record], config: CarConfig | None = None, plots_dir: str | Path | None = None,
                 settle_s: float = 2.0, smoother: bool = True, progress: Progress | None = None,
                 metadata: dict[str, str] | None = None) -> dict:
    """The live section, the offline re-run from the raw keys, their comparison and the failures (module doc).
    Plots (plots_dir) are of the live estimate. EvalError when there is no truth, or no estimate offline. With
    `metadata`: the live section's "mission" (the recording as driven; report.full_report)."""
    from services.runtime import carconfig

    config = config if config is not None else carconfig.load()
    recs = list(records)
    windows = outages.find(recs)
    exclude = outages.exclusion(windows)
    live = live_report(recs, config, plots_dir=plots_dir, settle_s=settle_s, exclude=exclude, metadata=metadata)
    offline = full_report(raw_only(recs), config, settle_s=settle_s, smoother=smoother, progress=progress,
                          exclude=exclude)
    return combine(live, offline, windows=windows)


def _num(v: float | None) -> str:
    if v is None:
        return "-"
    return str(v) if isinstance(v, int) else f"{v:.4g}"


def format_comparison(comparison: dict) -> str:
    figs = comparison["figures"]
    w0 = max([len(f["label"]) for f in figs.values()] + [6]) + 2
    lines = [f"{'figure':<{w0}}{'live':>12}{'offline':>12}{'diff':>10}",
             *(f"{f['label']:<{w0}}{_num(f['live']):>12}{_num(f['offline']):>12}"
               f"{'-' if f['rel_diff'] is None else format(100 * f['rel_diff'], '+.1f') + ' %':>10}"
               f"{'  ! worse' if f['worse'] else ''}" for f in figs.values()),
             f"(diff = (live - offline) / offline; ! = live more than {_pct(comparison['tolerance'])} worse than "
             f"offline (NEES: farther from {NEES_TARGET:g})"
             + ("; * the SLAM core's CPU time per scan: live the node's (its health), offline the re-run's)"
                if any(n.startswith("slam.update") for n in figs) else ")"),
             *(f"warning: {w}" for w in comparison.get("warnings", []))]
    return "\n".join(lines)


def _health_lines(health: dict, offline: dict) -> list[str]:
    """Per service: the live problem counts (health), and the offline core's where it ran and has any."""
    lines = ["live problem counts per service (the last health message of each process; offline: the re-run's core)"]
    if not health:
        lines.append("  (no health messages in the recording)")
    for svc, row in health.items():
        restarts = f" [{row['processes']} processes]" if row["processes"] > 1 else ""
        st = offline.get(svc, {})
        off = problem_counts(st.get("counts", {})) if st.get("ran") else {}
        lines.append(f"  {svc:<10} {_counts_text(row['problems'], limit=12) or 'none'}{restarts}"
                     + (f"  (offline: {_counts_text(off)})" if off else ""))
        if row["last_error"] and row["problems"]:
            lines.append(f"  {'':<10} last error: {row['last_error'][:160]}")
    return lines


def format_rerun(report: dict) -> str:
    """The live tables, what the offline re-run did, live vs offline per figure, health counts, failures."""
    live, offline = report["live"], report["offline"]
    lag, clock = live.get("sim_lag_max_s"), live.get("sim_clock")
    pace = ([f"(simulated-time clock: the simulator fell up to {lag:.1f} s behind real time; every receive "
             "stamp is the simulator's time, so that changes no content)"] if clock == "sim" and lag else [])
    parts = ["\n".join(outages.section(report.get("outages") or []))]
    parts += ["== live: what the services published, scored as recorded ==", *pace,
             format_report(live, pipeline=False),
             "== offline: the same recording re-processed from fsd/raw/** and the truth ==",
             "\n".join(_offline_lines(offline)),
             "== live vs offline ==", format_comparison(report["comparison"]),
             "\n".join(_health_lines(live.get("health", {}), offline.get("pipeline", {})))]
    fails = report["failures"]
    if fails:
        names = ", ".join(dict.fromkeys(f["service"] for f in fails))
        parts.append("\n".join([f"FAILED: {len(fails)} failure(s) of {names}", *(f"  {f['message']}" for f in fails)]))
    else:
        parts.append("no failures: every service published what the offline re-run expects")
    return "\n\n".join(parts)


def _offline_lines(offline: dict) -> list[str]:
    lines = []
    for name, st in offline.get("pipeline", {}).items():
        if st["ran"]:
            lines.append(f"  {name:<10} ran: {st['inputs']} in, {sum(st['outputs'].values())} out, "
                         f"{st['counts'].get('rejected', 0)} rejected, {st['wall_s']:.2f} s")
        else:
            lines.append(f"  {name:<10} not run: {st['reason']}")
    base = offline.get("baselines", {})
    if base:
        lines.append("  baselines (position RMSE [m]): " + ", ".join(
            f"{n} {_cell(b.get('position_rmse_m'), '.4g')}" for n, b in base.items()))
    return lines
