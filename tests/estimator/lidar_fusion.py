"""The estimator with and without LiDAR odometry and the SLAM pose (issue #15), on one recording completed once.

A recording of `fsd sim` (raw streams + truth, with LiDAR) is completed offline once (services/pipeline/offline.py:
gateway, ins, estimator, lidar, slam; the lidar and SLAM run on that first estimator's states, as live they run on
the estimator's), cached, and the estimator alone re-run on it per configuration: its STATE left out, the lidar
odometry and the SLAM poses kept. What one variant changes is then the estimator's inputs only, never the lidar's or
SLAM's (live they would see the new estimator's states: a second-order effect on deskew and SLAM's prediction).

    python -m tests.estimator.lidar_fusion RECORDING.mcap --window 35:65 --window 80:90 \
        --set services.estimator.noise.gnss.profile=rtk [--variant NAME=KEY=VALUE,KEY=VALUE ...]

Per variant: max and RMS position error inside each window (s from the first truth sample; the fault times of
`fsd sim --fault`) and its drift (the error's change since the window's start: the error against the map with an
uncorrected receiver), and the whole run's position / heading RMSE, NEES, the new inputs' fusion counts. Default
variants: today (no new input), lidar (odometry on), slam (SLAM pose on), both.
"""

from __future__ import annotations

import argparse
import os
import pickle
import time

import numpy as np

from schemas import keys
from services.common.record import Record
from services.estimator import eval as ev
from services.estimator.service import build_core
from services.runtime import carconfig
from services.runtime.carconfig import CarConfig

NS = 1_000_000_000
ON = "services.estimator.inputs"
VARIANTS = {"today": {}, "lidar": {f"{ON}.lidar_odometry": True}, "slam": {f"{ON}.slam_pose": True},
            "both": {f"{ON}.lidar_odometry": True, f"{ON}.slam_pose": True}}
ESTIMATOR_OUT = (keys.STATE, keys.ESTIMATOR_FILTER)


def completed(recording: str, config: CarConfig, cache: str | None = None) -> list[Record]:
    """The recording with every core's outputs (services/pipeline/offline.py), cached in `cache` (pickle)."""
    if cache and os.path.exists(cache):
        with open(cache, "rb") as f:
            return pickle.load(f)
    from services.pipeline.offline import complete
    from services.recorder.mcap_io import read_records

    recs = complete(read_records(recording), config, progress=lambda line: print(line, flush=True))
    if cache:
        with open(cache, "wb") as f:
            pickle.dump(recs, f)
    return recs


def without_estimator(records: list[Record]) -> list[Record]:
    return [r for r in records if not any(s.matches(r.key) for s in ESTIMATOR_OUT)]


def figures(records: list[Record], config: CarConfig, windows: list[tuple[float, float]]) -> dict:
    """One estimator run over `records` (no STATE in them): the run's figures and each window's errors."""
    core = build_core(config)
    rep = ev.evaluate(records, core=core, smoother=False, keep_series=True)
    est = rep["estimator"]
    series = rep["_series"]["estimator"]
    truth = rep["_truth"]
    t0 = int(truth.stamps[0])
    d = np.hypot(series["x"], series["y"])
    exy = np.stack([series["x"], series["y"]], axis=1)
    out = {"position_rmse_m": est["position_rmse_m"], "heading_rmse_deg": est["heading_rmse_deg"],
           "nees_mean": est.get("nees_mean"), "vx_rmse_mps": est["vx_rmse_mps"]}
    for a, b in windows:
        sel = (series["stamps"] >= t0 + a * NS) & (series["stamps"] <= t0 + b * NS)
        out[f"max_{a:g}_{b:g}"] = float(d[sel].max()) if sel.any() else float("nan")
        out[f"rms_{a:g}_{b:g}"] = float(np.sqrt(np.mean(d[sel] ** 2))) if sel.any() else float("nan")
        # the error's change since the window's start: with an uncorrected receiver the estimate (and the map ->
        # enu transform learnt from it) is off by the shared GNSS error then; this is the error against the map
        out[f"drift_{a:g}_{b:g}"] = float(np.hypot(*(exy[sel] - exy[sel][0]).T).max()) if sel.any() else float("nan")
    fusion = core.fusion.counters()
    for kind in ("lidar_odometry", "slam_pose"):
        if kind in fusion:
            out[kind] = {k: v for k, v in fusion[kind].items() if v}
    out["rejected"] = {k: v for k, v in core.counts.items()
                       if k.startswith(("rejected.lidar", "rejected.slam"))}
    return out


def kiss_icp_error(records: list[Record], spans_s: tuple[float, ...] = (10.0, 30.0)) -> dict:
    """kiss-icp's own error against the truth: per scan step (std of dx, dy, dtheta; its reported sigma) and the
    drift of its integrated steps over windows of `spans_s` (median and max end-point error, m)."""
    from schemas import decode

    msgs = ev.decode_records(records)
    truth = ev.truth_track(msgs["truth"], msgs["enu_ref"], (msgs["truth_origin"] or [None])[0])
    od = [decode(r.key, r.payload) for r in records if keys.LIDAR_ODOMETRY.matches(r.key)]
    _, a = truth.at(np.array([m.stamp_from for m in od]))
    _, b = truth.at(np.array([m.header.stamp for m in od]))
    c, s = np.cos(a["theta"]), np.sin(a["theta"])
    dx, dy = b["x"] - a["x"], b["y"] - a["y"]
    true = np.stack([c * dx + s * dy, -s * dx + c * dy, np.angle(np.exp(1j * (b["theta"] - a["theta"])))], 1)
    got = np.array([m.delta for m in od])
    err = got - true
    out = {"steps": len(od), "step_error_std": err.std(0).round(5).tolist(),
           "reported_sigma_median": np.median(np.sqrt([np.diag(m.cov) for m in od]), 0).round(5).tolist(),
           "scale_error": float(np.sum(got[:, 0] * true[:, 0]) / np.sum(true[:, 0] ** 2) - 1.0)}

    def end(deltas: np.ndarray) -> np.ndarray:
        x = np.zeros(3)
        for d in deltas:
            cx, sx = np.cos(x[2]), np.sin(x[2])
            x = x + np.array([cx * d[0] - sx * d[1], sx * d[0] + cx * d[1], d[2]])
        return x

    period = float(np.median([(m.header.stamp - m.stamp_from) / NS for m in od]))
    for span in spans_s:
        w = round(span / period)
        e = [np.hypot(*(end(got[i:i + w]) - end(true[i:i + w]))[:2]) for i in range(0, len(od) - w, 10)]
        out[f"drift_{span:g}s"] = {"median_m": float(np.median(e)), "max_m": float(np.max(e))} if e else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording")
    ap.add_argument("--cache", help="pickle of the completed recording (written once, then read)")
    ap.add_argument("--window", action="append", default=[], metavar="A:B", help="s from the first truth sample")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="car-config override, all runs")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=KEY=VALUE[,KEY=VALUE]",
                    help="instead of the default variants")
    ap.add_argument("--kiss-icp", action="store_true", help="also kiss-icp's own error and drift against the truth")
    a = ap.parse_args()
    base = carconfig.parse_set(a.set)
    windows = [tuple(float(v) for v in w.split(":")) for w in a.window]
    variants: dict[str, dict] = dict(VARIANTS)
    if a.variant:
        variants = {}
        for v in a.variant:
            name, _, sets = v.partition("=")
            variants[name] = carconfig.parse_set([s for s in sets.split(",") if s])
    t = time.monotonic()
    recs = without_estimator(completed(a.recording, carconfig.load(overrides=base), a.cache))
    print(f"completed recording: {len(recs)} records ({time.monotonic() - t:.0f} s)", flush=True)
    if a.kiss_icp:
        print(f"kiss-icp against the truth: {kiss_icp_error(recs)}", flush=True)
    for name, sets in variants.items():
        t = time.monotonic()
        row = figures(recs, carconfig.load(overrides={**base, **sets}), windows)  # type: ignore[arg-type]
        print(f"{name}: {row} ({time.monotonic() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
