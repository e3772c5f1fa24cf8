"""kiss-icp's odometry through a GNSS + Correvit outage on the simulator (issue #15), at test scale: 14 s of
trackdrive with the LiDAR, GNSS and Correvit out from 6 to 12 s (RTK on both sides, so that the outage's drift is
not lost in the receiver's error), completed offline once (gateway, ins, estimator, lidar: the lidar's deskew
from that estimator's states), then the estimator re-run with services.estimator.inputs.lidar_odometry on: the
max position error in the outage is lower than without (IMU + wheels). Longer runs and the SLAM pose:
tests/estimator/lidar_fusion.py, docs/benchmarks.md. Slow (27 s on 2 cores: the simulated LiDAR and kiss-icp).
"""

from __future__ import annotations

import numpy as np
import pytest

from services.estimator import eval as ev
from services.estimator.service import build_core
from services.pipeline.offline import complete
from services.runtime import carconfig
from services.sim.engine import SimEngine
from services.sim.engine import to_records as sim_records
from services.sim.faults import FaultPlan
from services.sim.track_builtin import builtin_track

from .lidar_fusion import without_estimator

pytestmark = pytest.mark.slow

NS = 1_000_000_000
OUTAGE = (6.0, 6.0)  # start, length [s]
RTK = {"sim.noise.gnss.profile": "rtk", "services.estimator.noise.gnss.profile": "rtk"}


def _outage_max(records, config, t0: int) -> tuple[float, dict]:
    core = build_core(config)
    rep = ev.evaluate(records, core=core, smoother=False, keep_series=True)
    s = rep["_series"]["estimator"]
    a, n = OUTAGE
    sel = (s["stamps"] >= t0 + a * NS) & (s["stamps"] <= t0 + (a + n) * NS)
    return float(np.hypot(s["x"], s["y"])[sel].max()), core.fusion.counters()


def test_lidar_odometry_lowers_the_outage_error() -> None:
    config = carconfig.load(overrides=RTK)
    a, n = OUTAGE
    faults = FaultPlan.parse([f"outage:gnss:{a}:{n}", f"outage:correvit:{a}:{n}"], 0)
    engine = SimEngine(config, builtin_track("trackdrive"), seed=0, faults=faults, t_max_s=a + n + 2.0)
    recs = without_estimator(complete(sim_records(engine), config, services=("gateway", "ins", "estimator", "lidar")))
    without, _ = _outage_max(recs, config, engine.epoch_ns)
    on = {**RTK, "services.estimator.inputs.lidar_odometry": True}
    with_lidar, counts = _outage_max(recs, carconfig.load(overrides=on), engine.epoch_ns)
    c = counts["lidar_odometry"]
    assert c["accepted"] > 0.9 * (a + n + 2.0) * 10 * 0.8, c  # nearly every scan's step
    assert with_lidar < without, (without, with_lidar)
    # R at the error kiss-icp makes here (1 cm per scan; its own covariance says 7 cm)
    tuned, _ = _outage_max(recs, carconfig.load(overrides={**on, "services.estimator.lidar_odometry_cov_scale": 0.04}),
                           engine.epoch_ns)
    print(f"outage max error: without {without:.3f} m, with lidar {with_lidar:.3f} m, R at its error {tuned:.3f} m")
    assert tuned < 0.7 * without, (without, tuned)
