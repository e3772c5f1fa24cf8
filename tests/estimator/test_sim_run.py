"""The estimator's acceptance checks on a simulated run (sim -> gateway + ins drivers -> estimator), at test
scale: 2 autocross laps (~55 s) with a clean stretch, two 10 m GNSS jumps, a 10 s GNSS outage, and every
message delivered up to 50 ms late.

The GNSS bias's time constant is shortened to 5 s (in the simulator and, through [noise.gnss], the filter):
with the default 60 s a 20 s stretch holds less than one independent draw of the common error, and its mean
NEES would say more about that one draw than about the filter. The full 10-lap trackdrive with the default
noise is run by hand (see the estimator's report). ~50 s on 2 cores (simulator and drivers included): slow.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools

import numpy as np
import pytest

from schemas.enums import StateFlags
from services.estimator import eval as ev
from services.estimator.core import EstimatorCore
from services.estimator.service import build_core
from services.runtime import carconfig
from services.runtime.carconfig import CarConfig

from .simrun import simulate

pytestmark = pytest.mark.slow

NS = 1_000_000_000
CLEAN = (3.0, 20.0)  # s from the start of the run: scored for RMSE and NEES
JUMP1, JUMP2 = 22.0, 25.0  # jump:gnss1, jump:gnss (both antennas), 10 m
OUTAGE = (30.0, 10.0)
FAULTS = (f"jump:gnss1:{JUMP1}:10", f"jump:gnss:{JUMP2}:10", f"outage:gnss:{OUTAGE[0]}:{OUTAGE[1]}",
          "delay:all:0.05")


def _config() -> CarConfig:
    base = carconfig.load()
    data = copy.deepcopy(base.data)
    data["noise"]["gnss"]["correlated_tau_s"] = 5.0
    return CarConfig(data, base.path)


@pytest.fixture(scope="module")
def run():
    config = _config()
    sim = simulate("autocross", laps=2, faults=FAULTS, config=config)
    cache: dict[int, object] = {}
    msgs = ev.decode_records(sim.records, cache)
    truth = ev.truth_track(msgs["truth"], msgs["enu_ref"][0], msgs["truth_origin"][0])
    return config, sim, cache, msgs, truth


def _states(core: EstimatorCore, sim, cache, delivery_order: bool = False) -> list:
    recs = ev.harness.ordered_inputs(core, sim.records)
    if delivery_order:  # as they arrive live: by delivery time (the delay fault moved it), not by stamp
        recs = sorted(recs, key=lambda r: r.log_time)
    out = []
    for r in recs:
        out.extend(m for _, m in core.handle(r.key, cache[id(r)]))
    out.extend(m for _, m in core.close())
    return out


@pytest.fixture(scope="module")
def ordered(run):
    config, sim, cache, _, _ = run
    events: list = []
    core = build_core(config, event_log=events)
    return core, _states(core, sim, cache), events


def _window(sim, a: float, b: float) -> tuple[int, int]:
    return sim.epoch_ns + int(a * NS), sim.epoch_ns + int(b * NS)


def _pos_err(track, truth, lo: int, hi: int) -> np.ndarray:
    inside, tr = truth.at(track.stamps)
    t = track.stamps[inside]
    keep = (t >= lo) & (t < hi)
    return np.hypot(track.states["x"][inside][keep] - tr["x"][keep], track.states["y"][inside][keep] - tr["y"][keep])


def _clip(track, lo: int, hi: int):
    keep = (track.stamps >= lo) & (track.stamps < hi)
    return ev.Track(track.stamps[keep], {k: v[keep] for k, v in track.states.items()},
                    None if track.P is None else track.P[keep])


def test_better_than_raw_gnss_near_the_smoother_and_consistent(run, ordered) -> None:
    _, sim, _, msgs, truth = run
    core, states, events = ordered
    lo, hi = _window(sim, *CLEAN)
    est, _ = ev.score(_clip(ev.state_track(states), lo, hi), truth)
    raw, _ = ev.score(_clip(ev.baselines.gnss_raw(msgs["gnss"], msgs["heading"], core.geometry), lo, hi), truth)
    smooth = ev.baselines.smoother(events, core.settings.fusion_config())
    sm, _ = ev.score(_clip(smooth, lo, hi), truth)
    assert est["samples"] > 3000 and raw["samples"] > 150
    assert est["position_rmse_m"] < raw["position_rmse_m"]
    assert est["heading_rmse_deg"] < 0.3 * raw["heading_rmse_deg"]
    assert est["position_rmse_m"] < 1.5 * sm["position_rmse_m"]
    assert est["heading_rmse_deg"] < 2.5 * sm["heading_rmse_deg"]  # the 1.5x target: the xfail test below
    assert 0.7 * 6 < est["nees_mean"] < 1.3 * 6, est["nees_mean"]
    assert 0.5 * 6 < sm["nees_mean"] < 1.5 * 6, sm["nees_mean"]


@pytest.mark.xfail(strict=True, reason="known gap (estimator issue): causal heading RMSE is ~1.7-1.9x the RTS "
                                       "smoother's, the target is 1.5x; q_r alone does not close it")
def test_heading_within_1_5x_of_the_smoother(run, ordered) -> None:
    _, sim, _, _, truth = run
    core, states, events = ordered
    lo, hi = _window(sim, *CLEAN)
    est, _ = ev.score(_clip(ev.state_track(states), lo, hi), truth)
    sm, _ = ev.score(_clip(ev.baselines.smoother(events, core.settings.fusion_config()), lo, hi), truth)
    assert est["heading_rmse_deg"] < 1.5 * sm["heading_rmse_deg"]


def test_ten_metre_jumps_do_not_move_the_estimate(run, ordered) -> None:
    _, sim, _, _, truth = run
    core, states, _ = ordered
    track = ev.state_track(states)
    for t in (JUMP1, JUMP2):
        err = _pos_err(track, truth, *_window(sim, t - 0.5, t + 2.0))
        assert err.max() < 0.3, (t, err.max())
    assert core.fusion.counters()["gnss"]["gated"] >= 3  # gnss1 once, then both antennas
    lo, hi = _window(sim, JUMP1 - 0.05, JUMP1 + 0.2)
    assert any(m.flags & StateFlags.GNSS_OUTLIER for m in states if lo <= m.header.stamp < hi)


def test_ten_second_outage_stays_within_1_5_m(run, ordered) -> None:
    _, sim, _, _, truth = run
    _, states, _ = ordered
    track = ev.state_track(states)
    start, length = OUTAGE
    err = _pos_err(track, truth, *_window(sim, start, start + length + 2.0))
    assert err.max() < 1.5, err.max()
    lo, hi = _window(sim, start + 1.0, start + length - 0.1)
    dr = [bool(m.flags & StateFlags.DEAD_RECKONING) for m in states if lo <= m.header.stamp < hi]
    assert dr and all(dr)
    after = _pos_err(track, truth, *_window(sim, start + length + 3.0, start + length + 6.0))
    assert after.max() < 0.15  # GNSS back: the estimate returns to it


def test_delivery_shuffled_within_50ms_gives_the_ordered_estimates(run) -> None:
    """Stamp order vs delivery order (the delay fault), with the output held 60 ms to absorb the jitter."""
    config, sim, cache, _, _ = run
    base = build_core(config)
    held = dataclasses.replace(base.settings, output_delay_s=0.06)
    arrival = sorted(ev.harness.ordered_inputs(base, sim.records), key=lambda r: r.log_time)
    assert sum(a.stamp > b.stamp for a, b in itertools.pairwise(arrival)) > 1000  # truly shuffled
    a = _states(EstimatorCore(held, base.geometry), sim, cache)
    late = EstimatorCore(held, base.geometry)
    b = _states(late, sim, cache, delivery_order=True)
    assert late.counts["late_applied"] == 0 and len(a) == len(b) > 10000
    for sa, sb in zip(a, b, strict=True):
        assert sa.header.stamp == sb.header.stamp and sa.flags == sb.flags
        np.testing.assert_allclose(sb.x, sa.x, atol=1e-6, rtol=0)
        np.testing.assert_allclose(sb.cov, sa.cov, atol=1e-6, rtol=0)
