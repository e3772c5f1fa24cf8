"""A simulated run as the estimator sees it, in memory: `fsd sim` (no LiDAR) -> the gateway and ins drivers
(harness.drive) -> their typed messages, plus the simulator's truth and origin. Also usable from the command
line for figures on longer runs: python -m tests.estimator.simrun --track trackdrive [--laps N] [--seed 0 1 2]
[--fault ...] [--set KEY=VALUE ...] (car-config overrides for the simulator and the estimator alike, e.g.
--set sim.noise.gnss.profile=sbas --set services.estimator.noise.gnss.profile=sbas). Per seed it prints the
figures, the heading against the models' bound (heading RMSE / (smoother's x heading_bound_ratio), target <= 1.1)
and the position NEES per axis beside the run's draw of the shared GNSS error (position_nees)."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass

import numpy as np

from schemas import keys
from services.common.record import Record
from services.gateway.service import build as build_gateway
from services.ins.service import build as build_ins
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
    shared_gnss: np.ndarray  # (N, 3): stamp (ns), x, y of the error both antennas share, at each GNSS sample


def _record_shared(engine: SimEngine, out: list[tuple[int, float, float]]) -> None:
    """Have the engine's sensors append (stamp, shared GNSS error x, y) at each GNSS sample (the simulator's truth
    of the error; a diagnostic, the estimator never sees it)."""
    sensors = engine.sensors
    inner = sensors._sample

    def sample(kind: str, t_ns: int, t: dict[str, float], dt: float) -> list:
        res = inner(kind, t_ns, t, dt)
        if kind == "gnss":
            x, y = sensors.gnss_common.x[:2]
            out.append((engine.epoch_ns + t_ns, float(x), float(y)))
        return res

    sensors._sample = sample  # type: ignore[method-assign]


def simulate(track: str = "autocross", laps: int | None = None, faults: tuple[str, ...] = (), seed: int = 0,
             config: CarConfig | None = None) -> SimRun:
    config = config or carconfig.load()
    tr = builtin_track(track)
    if laps is not None:
        tr.laps = laps
    engine = SimEngine(config, tr, seed=seed, lidar=False, faults=FaultPlan.parse(list(faults), seed))
    shared: list[tuple[int, float, float]] = []
    _record_shared(engine, shared)
    raw = list(sim_records(engine))
    out = [r for r in raw if keys.TRUTH_STATE.matches(r.key) or keys.TRUTH_ORIGIN.matches(r.key)]
    for build in (build_gateway, build_ins):
        core, _ = build(config)
        out.extend(harness.drive(core, raw))
    return SimRun(out, engine.epoch_ns, np.array(shared, dtype=float).reshape(-1, 3))


def position_nees(report: dict, shared: np.ndarray, sigma_b: float) -> dict[str, float]:
    """Per axis (x, y): the estimator's position NEES beside the run's draw c of the shared GNSS error (SimRun's
    shared_gnss, at the scored stamps). shared_x = mean(c_x^2) / sigma_b^2: the draw's variance over the one the
    filter assumes (its gnss_bias sigma); expected_x = mean(c_x^2) / mean(P_xx): the NEES if the estimate's error
    were that error; p_over_prior_x = sqrt(mean P_xx) / sigma_b; corr_x, gain_x: correlation and regression slope
    of the estimate's error on c. Needs evaluate(keep_series=True)."""
    est = report["_series"]["estimator"]
    var = np.square(est["sigma3"][:, :2] / 3.0)
    t = est["stamps"].astype(float)
    out: dict[str, float] = {}
    for i, axis in enumerate("xy"):
        e = est[axis]
        c = np.interp(t, shared[:, 0], shared[:, 1 + i])
        out[f"nees_{axis}"] = float(np.mean(np.square(e) / var[:, i]))
        out[f"shared_{axis}"] = float(np.mean(np.square(c))) / sigma_b**2
        out[f"expected_{axis}"] = float(np.mean(np.square(c)) / np.mean(var[:, i]))
        out[f"p_over_prior_{axis}"] = float(np.sqrt(np.mean(var[:, i]))) / sigma_b
        out[f"corr_{axis}"] = float(np.corrcoef(e, c)[0, 1])
        out[f"gain_{axis}"] = float(np.dot(e, c) / np.dot(c, c))
    return out


def summary(report: dict, run: SimRun, sigma_b: float) -> dict[str, float]:
    """The figures the command line prints per seed (and averages over seeds)."""
    est, sm = report["estimator"], report["baselines"]["smoother"]
    ratio = est["heading_bound_ratio"]
    row = {"nees_mean": est["nees_mean"], "position_ratio": est["position_rmse_m"] / sm["position_rmse_m"],
           "heading_ratio": est["heading_rmse_deg"] / sm["heading_rmse_deg"], "heading_bound": ratio,
           "heading_vs_bound": est["heading_rmse_deg"] / (sm["heading_rmse_deg"] * ratio)}
    row.update(position_nees(report, run.shared_gnss, sigma_b))
    return row


def main() -> None:
    from services.estimator.eval import evaluate, format_table, public
    from services.estimator.service import settings_from_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--track", default="trackdrive")
    ap.add_argument("--laps", type=int)
    ap.add_argument("--seed", type=int, nargs="+", default=[0], help="one run per seed; with several, a summary")
    ap.add_argument("--fault", action="append", default=[])
    ap.add_argument("--json")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="car-config override (dotted key; repeatable), e.g. sim.noise.gnss.profile=sbas (the "
                         "simulator's truth) or services.estimator.noise.gnss.profile=sbas (the filter's assumption)")
    a = ap.parse_args()
    config = carconfig.load(overrides=carconfig.parse_set(a.set))
    sigma_b = settings_from_config(config).gnss_bias_std_m
    rows = []
    for seed in a.seed:
        t0 = time.monotonic()
        run = simulate(a.track, a.laps, tuple(a.fault), seed, config=config)
        rep = evaluate(run.records, config=config, keep_series=True)
        print(f"seed {seed}:")
        print(format_table(rep))
        rows.append(summary(rep, run, sigma_b))
        print("  heading vs smoother {heading_ratio:.3f} (the models' bound {heading_bound:.3f}; heading / (smoother "
              "x bound) {heading_vs_bound:.3f}, target <= 1.1), position vs smoother {position_ratio:.3f}"
              .format(**rows[-1]), f"({time.monotonic() - t0:.0f} s)")
        print("  position NEES x {nees_x:.2f} y {nees_y:.2f}; the shared GNSS error's draw over the filter's "
              "sigma^2 x {shared_x:.2f} y {shared_y:.2f}, over its mean P x {expected_x:.2f} y {expected_y:.2f}; "
              "sqrt(mean P) / sigma x {p_over_prior_x:.2f} y {p_over_prior_y:.2f}; corr(error, shared) x "
              "{corr_x:.2f} y {corr_y:.2f}, slope x {gain_x:.2f} y {gain_y:.2f}".format(**rows[-1]), flush=True)
        if a.json:
            with open(a.json if len(a.seed) == 1 else a.json.replace(".json", f"_{seed}.json"), "w") as f:
                json.dump(public(rep), f, indent=1)
    if len(rows) > 1:
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        worst = max(r["heading_vs_bound"] for r in rows)
        print("over seeds {}: mean NEES {nees_mean:.2f}, heading ratio {heading_ratio:.3f} (bound "
              "{heading_bound:.3f}; heading / (smoother x bound) mean {heading_vs_bound:.3f}".format(a.seed, **mean)
              + f", worst {worst:.3f}, target <= 1.1), position ratio {mean['position_ratio']:.3f}, position NEES "
              f"x {mean['nees_x']:.2f} y {mean['nees_y']:.2f}")


if __name__ == "__main__":
    main()
