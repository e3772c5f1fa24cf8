"""`fsd eval`: the estimator (and its baselines) against the simulator's ground truth.

Frames: truth (TRUTH_STATE) is in the simulator's world frame, a local ENU frame with the geodetic origin
TRUTH_ORIGIN; the estimator's enu frame has its origin at p_ref (ENU_REF). Truth poses are carried over
through ECEF (services.common.geodesy.EnuFrame), headings turned by the angle between the two frames' east
axes at each point. Without TRUTH_ORIGIN or ENU_REF the two frames are taken to be the same. The origin is
fixed per run (ENU_REF is latched, so a restarted ins keeps it); should the recording still hold a second
origin, each estimate is scored in the frame it was made in: the truth is carried into every ENU_REF and, from
the stamp a new one first appears, compared in that one ("enu_refs" counts them).

Truth is interpolated (linearly, heading unwrapped) at each estimate's stamp; estimates outside the truth's
time span, before initialisation (NOT_INITIALISED) or in the first `settle_s` after it, or before 0.5 s after
every input has been seen once (`_ready_ns`), are not scored, nor those
inside `exclude` (the report's outage windows, services/pipeline/outages.py).
Figures per track: RMSE and max of position (m), heading (deg), v_x, v_y (m/s), yaw rate (deg/s), and the
mean NEES over the 6 states where a covariance exists (a consistent filter gives about 6). With the smoother, the
estimator's "heading_bound_ratio" (heading_bound_ratio()): the heading RMSE over the smoother's that the models
themselves predict; the target is heading RMSE <= 1.1 x smoother heading RMSE x that ratio (issue #15).
"""

from __future__ import annotations

import functools
import math
import operator
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from schemas import SchemaError, decode, keys
from schemas.codec import decode_as
from schemas.enums import StateFlags
from schemas.messages import EnuReference, VehicleState
from services.common.angles import wrap
from services.common.geodesy import EnuFrame
from services.common.record import Record
from services.estimator import baselines
from services.estimator.baselines import Track
from services.estimator.core import INPUTS, STATE_KEY, TIMEOUT_FLAGS, EstimatorCore
from services.runtime import harness

STATE_NAMES = ("x", "y", "theta", "vx", "vy", "r")
INPUT_KEYS = {
    "imu": keys.IMU, "gnss": keys.GNSS_FIX, "heading": keys.HEADING, "correvit": keys.CORREVIT,
    "wheels": keys.WHEELS, "steering": keys.STEERING, "enu_ref": keys.ENU_REF, "ins": keys.INS,
}


# the estimator's optional inputs (settings.Inputs): decoded by run_core, and counted, when the core reads them
OPTIONAL_INPUTS = {"lidar_odometry": keys.LIDAR_ODOMETRY, "slam_pose": keys.SLAM_POSE}
OPTIONAL_KEYS = tuple(OPTIONAL_INPUTS.values())


class EvalError(ValueError):
    """The recording cannot be evaluated (no truth, nothing to score)."""


@dataclass
class Truth:
    stamps: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta_unwrapped: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    r: np.ndarray
    # (first stamp, the truth in that ENU frame): an ENU_REF that changed during the recording
    later: tuple[tuple[int, Truth], ...] = ()

    def at(self, t: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(mask of stamps inside the truth's span, truth states at those stamps, each in its ENU frame)."""
        inside, out = self._at(t)
        for t_from, other in self.later:
            sel = t[inside] >= t_from
            if sel.any():
                _, o = other._at(t[inside][sel])
                for k in out:
                    out[k][sel] = o[k]
        return inside, out

    def _at(self, t: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        inside = (t >= self.stamps[0]) & (t <= self.stamps[-1])
        tt = t[inside].astype(float)
        ts = self.stamps.astype(float)
        out = {name: np.interp(tt, ts, getattr(self, name)) for name in ("x", "y", "vx", "vy", "r")}
        out["theta"] = wrap(np.interp(tt, ts, self.theta_unwrapped))
        return inside, out


def _frames(ref: EnuReference | None, origin: EnuReference | None) -> tuple[EnuFrame, EnuFrame] | None:
    if ref is None or origin is None:
        return None
    return EnuFrame(origin.lat, origin.lon, origin.alt), EnuFrame(ref.lat, ref.lon, ref.alt)


def distinct_refs(refs: Sequence[EnuReference]) -> list[EnuReference]:
    """The ENU_REFs in stamp order where the origin changed (the first, then each different one)."""
    out: list[EnuReference] = []
    for m in sorted(refs, key=lambda m: m.header.stamp):
        if not out or float(np.max(np.abs(out[-1].ecef - m.ecef))) > 1e-3:
            out.append(m)
    return out


def truth_track(truth_msgs: list, ref: EnuReference | Sequence[EnuReference] | None,
                origin: EnuReference | None) -> Truth:
    """The truth in the estimator's ENU frame; `ref` one ENU_REF or all of the recording's (module doc)."""
    refs = distinct_refs([ref] if isinstance(ref, EnuReference) else list(ref or []))
    if len(refs) > 1:
        first = truth_track(truth_msgs, refs[0], origin)
        first.later = tuple((m.header.stamp, truth_track(truth_msgs, m, origin)) for m in refs[1:])
        return first
    ref = refs[0] if refs else None
    if not truth_msgs:
        raise EvalError("the recording has no truth (fsd/truth/state): nothing to compare with")
    truth_msgs = sorted(truth_msgs, key=lambda m: m.header.stamp)
    t = np.array([m.header.stamp for m in truth_msgs], dtype=np.int64)
    pose = np.array([m.pose for m in truth_msgs])
    x, y, th = pose[:, 0], pose[:, 1], pose[:, 2]
    frames = _frames(ref, origin)
    if frames is not None:
        world, est = frames
        p = np.stack([x, y, np.zeros_like(x)], axis=1)
        q = p + np.stack([np.cos(th), np.sin(th), np.zeros_like(x)], axis=1)
        pe = est.ecef_to_enu(world.enu_to_ecef(p))
        qe = est.ecef_to_enu(world.enu_to_ecef(q))
        x, y = pe[:, 0], pe[:, 1]
        th = np.arctan2(qe[:, 1] - pe[:, 1], qe[:, 0] - pe[:, 0])
    vel = np.array([m.vel for m in truth_msgs])
    r = np.array([m.yaw_rate for m in truth_msgs])
    return Truth(t, x, y, np.unwrap(th), vel[:, 0], vel[:, 1], r)


def score(track: Track, truth: Truth, settle_from_ns: int | None = None,
          exclude: Sequence[tuple[int, int]] = ()) -> tuple[dict, dict]:
    """(figures, error series) of one track; series: stamps, per-state errors, 3-sigma where P exists.
    Samples inside an `exclude` interval (ns, closed) are not scored."""
    t = track.stamps
    keep = np.ones(len(t), bool) if settle_from_ns is None else t >= settle_from_ns
    for a, b in exclude:
        keep &= (t < a) | (t > b)
    inside, tr = truth.at(t)
    keep_in = keep[inside]
    idx = np.flatnonzero(inside)[keep_in]
    figures: dict[str, float | int] = {"samples": int(idx.size)}
    series: dict[str, np.ndarray] = {"stamps": t[idx]}
    if not idx.size:
        return figures, series
    err: dict[str, np.ndarray] = {}
    for name in STATE_NAMES:
        if name in track.states:
            e = track.states[name][idx] - tr[name][keep_in]
            err[name] = wrap(e) if name == "theta" else e
    if "x" in err and "y" in err:
        d = np.hypot(err["x"], err["y"])
        figures["position_rmse_m"] = _rms(d)
        figures["position_max_m"] = float(d.max())
    for name, label, k in (("theta", "heading", "deg"), ("vx", "vx", "mps"), ("vy", "vy", "mps"),
                           ("r", "yaw_rate", "dps")):
        if name in err:
            scale = math.degrees(1.0) if k in ("deg", "dps") else 1.0
            figures[f"{label}_rmse_{k}"] = _rms(err[name]) * scale
            figures[f"{label}_max_{k}"] = float(np.abs(err[name]).max()) * scale
    if track.P is not None and len(err) == 6:
        e = np.stack([err[n] for n in STATE_NAMES], axis=1)
        p = track.P[idx]
        nees = np.einsum("ni,ni->n", e, np.linalg.solve(p, e[..., None])[..., 0])
        figures["nees_mean"] = float(nees.mean())
        series["sigma3"] = 3.0 * np.sqrt(np.diagonal(p, axis1=1, axis2=2))
    series.update(err)
    return figures, series


def heading_bound_ratio(filt: dict[str, np.ndarray], smooth: dict[str, np.ndarray]) -> float | None:
    """sqrt(mean P_theta of the filter / mean P_theta of the RTS smoother), each over its scored samples
    (score()'s series; None without both covariances). For a linear Gaussian model with matched noise the
    Kalman filter is the best causal estimator, so no causal filter beats the smoother by less than this ratio
    on average: the heading's target is relative to it, not to the smoother alone."""
    if "sigma3" not in filt or "sigma3" not in smooth or not len(filt["sigma3"]) or not len(smooth["sigma3"]):
        return None
    var = [float(np.mean(np.square(s["sigma3"][:, 2] / 3.0))) for s in (filt, smooth)]
    return math.sqrt(var[0] / var[1]) if var[1] > 0.0 else None


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def decode_records(records: Iterable[Record], cache: dict[int, object] | None = None) -> dict[str, list]:
    """Decoded messages by stream name (state, truth, truth_origin and the inputs); undecodable skipped.
    With `cache`, each decoded message is also kept under id(record)."""
    wanted = {"state": keys.STATE, "truth": keys.TRUTH_STATE, "truth_origin": keys.TRUTH_ORIGIN, **INPUT_KEYS}
    out: dict[str, list] = {name: [] for name in wanted}
    by_key: dict[str, tuple[str, type] | None] = {}
    for r in records:
        hit = by_key.get(r.key, ())
        if hit == ():
            name = next((n for n, s in wanted.items() if s.matches(r.key)), None)
            hit = by_key[r.key] = None if name is None else (name, wanted[name].type)
        if hit is None:
            continue
        try:
            m = decode_as(hit[1], r.payload, r.key)  # the type resolved once per key
        except SchemaError:
            continue
        out[hit[0]].append(m)
        if cache is not None:
            cache[id(r)] = m
    return out


def run_core(core: EstimatorCore, records: list[Record], cache: dict[int, object]) -> list[VehicleState]:
    """The core's states over the recording in harness order (stamp, then file order), reusing decoded messages
    (its filter snapshots left out)."""
    out: list = []
    for r in harness.ordered_inputs(core, records):
        m = cache.get(id(r))
        if m is None and any(s.matches(r.key) for s in OPTIONAL_KEYS):  # not read by decode_records
            try:
                m = cache[id(r)] = decode(r.key, r.payload)
            except SchemaError:
                m = None
        if m is None:
            continue  # undecodable
        out.extend(msg for key, msg in core.handle(r.key, m) if key == STATE_KEY)
    out.extend(msg for key, msg in core.close() if key == STATE_KEY)
    return out


# scoring starts settle_s after initialisation and READY_SETTLE_NS after every input has been seen (at most
# READY_WAIT_S after initialisation), whichever is later
READY_WAIT_S = 10.0
READY_SETTLE_NS = 500_000_000
TIMEOUTS = functools.reduce(operator.or_, (int(f) for f in TIMEOUT_FLAGS.values()))


def _ready_ns(states: list[VehicleState], initialised_ns: int) -> int:
    """The first stamp at which the estimator had every input the run has (no timeout flag of an input that is
    ever present), at most READY_WAIT_S after its initialisation: before that it is still starting (in the
    simulator the CAN streams begin only once the gateway's clock has synced, ~2 s in; until then v_x is the
    IMU's alone, metres per second off at standstill, and the first wheel sample, arriving a few ms after its
    stamp, leaves a live-only transient of a few states)."""
    seen = 0  # the inputs this run has at all (a recording without the dual-antenna heading never clears it)
    for m in states:
        seen |= ~m.flags & TIMEOUTS
    limit = initialised_ns + int(READY_WAIT_S * 1e9)
    starting = StateFlags.NOT_INITIALISED | seen
    ready = min((m.header.stamp for m in states if not m.flags & starting and m.header.stamp >= initialised_ns),
                default=limit)
    return min(ready, limit)


def state_track(states: list[VehicleState]) -> Track:
    ok = sorted((m for m in states if not m.flags & StateFlags.NOT_INITIALISED), key=lambda m: m.header.stamp)
    t = np.array([m.header.stamp for m in ok], dtype=np.int64)
    x = np.array([m.x for m in ok]).reshape(-1, 6)
    p = np.array([m.cov for m in ok]).reshape(-1, 6, 6)
    return Track(t, {n: x[:, i] for i, n in enumerate(STATE_NAMES)}, p)


def evaluate(records: Iterable[Record], core: EstimatorCore | None = None, config=None, settle_s: float = 2.0,
             smoother: bool = True, keep_series: bool = False, exclude: Sequence[tuple[int, int]] = ()) -> dict:
    """Score the recording's STATE (or, when it has none, the core run over it) and the baselines, outside the
    `exclude` intervals (stamps, ns).

    core: the EstimatorCore to run when the recording has no STATE (default: built from `config`, the car
    config, default deploy/car.toml). With keep_series the report holds numpy error series under "_series"
    and the tracks under "_tracks" (for plots; not JSON).
    """
    records = list(records)
    cache: dict[int, object] = {}
    msgs = decode_records(records, cache)
    origin = (msgs["truth_origin"] or [None])[0]
    truth = truth_track(msgs["truth"], msgs["enu_ref"], origin)
    if core is None:
        from services.estimator.service import build_core
        from services.runtime import carconfig

        core = build_core(config if config is not None else carconfig.load())
    source = "recording"
    events: list[tuple] = []
    if msgs["state"] and smoother:
        # the recording's own states; the core runs only to collect the fused events for the smoother
        core.event_log = events
        run_core(core, records, cache)
    elif not msgs["state"]:
        source = "core"
        core.event_log = events
        msgs["state"] = run_core(core, records, cache)
    states = msgs["state"]
    est = state_track(states)
    if not len(est):
        raise EvalError("no initialised estimate in the recording")
    settle_from = max(int(est.stamps[0] + settle_s * 1e9), _ready_ns(states, int(est.stamps[0])) + READY_SETTLE_NS)
    report: dict = {"source": source, "settle_s": settle_s,
                    "span_s": round(float(truth.stamps[-1] - truth.stamps[0]) / 1e9, 3),
                    "frames": "converted" if _frames((msgs["enu_ref"] or [None])[0], origin) else "assumed equal",
                    "enu_refs": len(distinct_refs(msgs["enu_ref"]))}
    fig, ser = score(est, truth, settle_from, exclude)
    fig["messages"] = _message_counts(msgs, core if events or source == "core" else None)
    flags = Counter()
    for m in states:
        for f in StateFlags:
            if m.flags & f:
                flags[f.name] += 1
    fig["flags"] = {k: round(v / len(states), 4) for k, v in sorted(flags.items())}
    report["estimator"] = fig
    series = {"estimator": ser}
    tracks = {"estimator": est}
    base: dict[str, dict] = {}
    geometry = core.geometry
    if msgs["gnss"]:
        tracks["gnss_raw"] = baselines.gnss_raw(msgs["gnss"], msgs["heading"], geometry)
    if msgs["ins"]:
        tracks["ins_solution"] = baselines.ins_solution(msgs["ins"])
    if smoother and events:
        tracks["smoother"] = baselines.smoother(events, core.settings.fusion_config())
    for name, tr in tracks.items():
        if name == "estimator":
            continue
        base[name], series[name] = score(tr, truth, settle_from, exclude)
    report["baselines"] = base
    if "smoother" in series:
        ratio = heading_bound_ratio(ser, series["smoother"])
        if ratio is not None:
            fig["heading_bound_ratio"] = ratio
    if keep_series:
        report["_series"] = series
        report["_tracks"] = tracks
        report["_truth"] = truth
    return report


def _message_counts(msgs: dict[str, list], core: EstimatorCore | None) -> dict:
    """Messages per input in the recording; with the core that ran: its rejections and fusion outcomes."""
    counts: dict[str, dict[str, int]] = {name: {"received": len(msgs[name])} for name in INPUT_KEYS}
    if core is None:
        return counts
    for name in INPUTS:
        if name in OPTIONAL_INPUTS and not core.counts.get(f"in.{name}"):
            continue  # off (not subscribed): the report stays today's
        row = counts.setdefault(name, {})
        row["seen_by_core"] = int(core.counts.get(f"in.{name}", 0))
        prefix = f"rejected.{name}."
        for k, v in sorted(core.counts.items()):
            if k.startswith(prefix):
                row[f"rejected_{k[len(prefix):]}"] = int(v)
    counts["wheels"]["slipping_wheel_samples"] = int(
        sum(v for k, v in core.counts.items() if k.startswith("wheel_slip.")))
    counts["fusion"] = {f"{kind}.{k}": v for kind, c in sorted(core.fusion.counters().items())
                        for k, v in c.items() if v}
    return counts


METRICS = (("position_rmse_m", "position RMSE [m]"), ("position_max_m", "position max [m]"),
           ("heading_rmse_deg", "heading RMSE [deg]"), ("heading_max_deg", "heading max [deg]"),
           ("heading_bound_ratio", "heading bound (x smoother)"),
           ("vx_rmse_mps", "v_x RMSE [m/s]"), ("vy_rmse_mps", "v_y RMSE [m/s]"),
           ("yaw_rate_rmse_dps", "yaw rate RMSE [deg/s]"), ("nees_mean", "NEES mean (6 dof)"),
           ("samples", "samples"))


def format_table(report: dict) -> str:
    """The figures of the estimator and each baseline as a text table."""
    cols = {"estimator": report["estimator"], **report.get("baselines", {})}
    names = list(cols)
    w0 = max(len(label) for _, label in METRICS) + 2
    lines = [" " * w0 + "".join(f"{n:>14}" for n in names)]
    for key, label in METRICS:
        cells = []
        for n in names:
            v = cols[n].get(key)
            cells.append(f"{'-':>14}" if v is None else f"{v:>14.4g}" if isinstance(v, float) else f"{v:>14}")
        lines.append(f"{label:<{w0}}" + "".join(cells))
    check = heading_check(report)
    if check:
        lines.append(check)
    refs = report.get("enu_refs", 1)
    lines.append(f"(source: {report['source']}, frames {report['frames']}"
                 + (f" ({refs} ENU origins, each estimate scored in its own)" if refs > 1 else "")
                 + f", first {report['settle_s']} s after initialisation and 0.5 s after every input's first "
                   f"not scored, span {report['span_s']} s)")
    return "\n".join(lines)


def heading_check(report: dict, tolerance: float = 1.1) -> str:
    """One line: the heading RMSE against the models' bound (tolerance x smoother RMSE x heading_bound_ratio);
    empty without the smoother."""
    est, sm = report["estimator"], report.get("baselines", {}).get("smoother", {})
    ratio, h, h_sm = est.get("heading_bound_ratio"), est.get("heading_rmse_deg"), sm.get("heading_rmse_deg")
    if ratio is None or h is None or not h_sm:
        return ""
    limit = tolerance * h_sm * ratio
    return (f"heading RMSE {h:.4g} deg = {h / h_sm:.3f}x the smoother's; the models' bound (sqrt(mean P_theta "
            f"filter / smoother)) {ratio:.3f}x, target <= {tolerance:g} x {ratio:.3f} x {h_sm:.4g} = {limit:.4g} "
            f"deg: {'met' if h <= limit else 'NOT met'}")


def public(report: dict) -> dict:
    """The report without its numpy attachments (JSON-ready)."""
    return {k: v for k, v in report.items() if not k.startswith("_")}
