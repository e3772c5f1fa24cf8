"""`fsd eval` section "lidar": detected cones (CONES) against the simulator's truth (TRUTH_CONES, TRUTH_STATE).

Per CONES message at stamp t: the true cones are moved into body with the true pose at t (interpolated) and
matched one-to-one to the detections, nearest pairs first, within `gate_m`. Ranges are from the LiDAR's
position in body (`sensor_xy`, default the car config's mounting). recall_by_range: matched / true cones in
the bin (recall: over every bin); precision: matched / detections within 30 m; colour accuracy (per bin and
over every bin): matched cones whose colour is right (UNKNOWN counts as wrong); position_error_m over matched
cones; latency_ms: log_time - stamp of the CONES records (the receive / publish time minus the scan's newest
column).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from schemas import SchemaError, decode, keys
from services.lidar.tracks import match

BINS = ((0.0, 5.0), (5.0, 10.0), (10.0, 15.0), (15.0, 20.0), (20.0, 30.0))
MAX_RANGE = BINS[-1][1]


def _bin_names() -> list[str]:
    return [f"{lo:g}-{hi:g}" for lo, hi in BINS]


def _pose_interp(states: np.ndarray, t: int) -> np.ndarray | None:
    if len(states) == 0 or t < states[0, 0] or t > states[-1, 0]:
        return None
    return np.array([np.interp(t, states[:, 0], states[:, i]) for i in (1, 2, 3)])


def _percentiles(values: list[float], scale: float = 1.0) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p95": None}
    a = np.asarray(values) * scale
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95))}


def evaluate_lidar(records: Iterable, sensor_xy: Iterable[float] | None = None, gate_m: float = 0.5) -> dict:
    """Records (key, payload, stamp, log_time) of a run -> {"lidar": {...}} (figures None where undefined)."""
    if sensor_xy is None:
        from services.runtime.carconfig import load
        sensor_xy = load().mounting("lidar").xy
    sxy = np.asarray(list(sensor_xy), dtype=float)
    truth_cones, states, dets, latency = None, [], [], []
    for r in records:
        try:
            if keys.CONES.matches(r.key):
                msg = decode(r.key, r.payload)
                dets.append(msg)
                latency.append((r.log_time - msg.header.stamp) / 1e6)
            elif keys.TRUTH_STATE.matches(r.key):
                msg = decode(r.key, r.payload)
                states.append((msg.header.stamp, *msg.pose))
            elif keys.TRUTH_CONES.matches(r.key):
                truth_cones = decode(r.key, r.payload)
        except SchemaError:
            continue
    names = _bin_names()
    n_true = dict.fromkeys(names, 0)
    n_hit = dict.fromkeys(names, 0)
    n_col = dict.fromkeys(names, 0)
    n_det = n_det_ok = 0
    errors: list[float] = []
    st = np.array(sorted(states)) if states else np.zeros((0, 4))
    if len(st):
        st[:, 3] = np.unwrap(st[:, 3])
    for msg in dets if truth_cones is not None else []:
        pose = _pose_interp(st, msg.header.stamp)
        if pose is None:
            continue
        c, s = np.cos(pose[2]), np.sin(pose[2])
        rel = truth_cones.xy - pose[:2]
        body = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]])
        rng_t = np.hypot(*(body - sxy).T)
        near = np.flatnonzero(rng_t < MAX_RANGE + gate_m)
        det_r = np.hypot(*(msg.xy - sxy).T) if len(msg.xy) else np.zeros(0)
        pairs = match(msg.xy, body[near], gate_m)
        hit = {near[j]: (i, d) for i, j, d in pairs}
        in_range = det_r < MAX_RANGE
        n_det += int(in_range.sum())
        n_det_ok += sum(1 for i, _, _ in pairs if in_range[i])
        for name, (lo, hi) in zip(names, BINS, strict=True):
            for j in np.flatnonzero((rng_t >= lo) & (rng_t < hi)):
                n_true[name] += 1
                if j in hit:
                    i, d = hit[j]
                    n_hit[name] += 1
                    n_col[name] += int(msg.colour[i] == truth_cones.colour[j])
                    errors.append(d)

    def ratio(a: int, b: int) -> float | None:
        return a / b if b else None

    lat = _percentiles(latency)
    return {"lidar": {
        "recall_by_range": {k: ratio(n_hit[k], n_true[k]) for k in names},
        "recall": ratio(sum(n_hit.values()), sum(n_true.values())),
        "precision": ratio(n_det_ok, n_det),
        "colour_accuracy_by_range": {k: ratio(n_col[k], n_hit[k]) for k in names},
        "colour_accuracy": ratio(sum(n_col.values()), sum(n_hit.values())),
        "position_error_m": _percentiles(errors),
        "latency_ms": {"p50": lat["median"], "p95": lat["p95"]},
        "scans": len(dets),
        "true_cones_by_range": n_true,
    }}
