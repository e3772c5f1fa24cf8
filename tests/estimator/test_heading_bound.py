"""The heading against the models' own bound (issue #15): on simulated runs with the default car config (the
thesis's sensors, the per-run errors on), heading RMSE <= 1.1 x smoother heading RMSE x heading_bound_ratio,
where heading_bound_ratio = sqrt(mean P_theta of the filter / mean P_theta of the RTS smoother) (eval.py): no
causal filter with these models beats the smoother by less than that on average. This replaces the former
"heading within 1.5x of the smoother", which the models themselves rule out (their ratio is ~1.5-1.9).

At test scale: a 2-lap trackdrive (~50 s simulated), one seed (the suite's time); the 10-lap x 4-seed figures
are measured by hand (`python -m tests.estimator.simrun --track trackdrive --seed 0 1 2 3`, docs/benchmarks.md).
Slow (~1 min on 2 cores: simulator, drivers, filter and smoother).
"""

from __future__ import annotations

import pytest

from services.estimator.eval import evaluate, heading_check
from services.runtime import carconfig

from .simrun import simulate

pytestmark = pytest.mark.slow

TOLERANCE = 1.1


@pytest.mark.parametrize("seed", [0])  # seed 1 measured 0.80 of the limit, seed 0 0.86: the tighter one
def test_heading_within_the_models_bound(seed: int) -> None:
    config = carconfig.load()
    rep = evaluate(simulate("trackdrive", laps=2, seed=seed, config=config).records, config=config)
    est, sm = rep["estimator"], rep["baselines"]["smoother"]
    ratio = est["heading_bound_ratio"]
    assert 1.0 < ratio < 3.0, ratio  # the smoother's P_theta below the filter's
    limit = TOLERANCE * sm["heading_rmse_deg"] * ratio
    assert est["heading_rmse_deg"] <= limit, heading_check(rep, TOLERANCE)
    assert est["heading_rmse_deg"] < 0.3 * rep["baselines"]["gnss_raw"]["heading_rmse_deg"]
