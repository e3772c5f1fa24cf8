"""A 10 s GNSS outage mid-lap while the stack drives on its own perception (issue #16's fault target): the car
still completes the autocross lap clean. `fsd sim` with its default driver (the stack, every service in-process
on the simulated sensors) and `--fault outage:gnss:15:10` (both antennas and the heading, 15-25 s of simulated
time, mid-lap); the estimator dead-reckons through it (its flag says so) while the planner drives on SLAM's
pose carried forward by the estimator's odometry. ~45 s simulated, about a minute on 2 cores."""

from __future__ import annotations

import json

import pytest

from schemas import decode, keys
from schemas.enums import StateFlags
from services.common.timebase import SIM_EPOCH_NS
from services.recorder.mcap_io import read_records

START_S, LENGTH_S = 15.0, 10.0


@pytest.mark.slow
def test_a_gnss_outage_mid_lap_still_completes_clean(tmp_path, capsys) -> None:
    from services.cli.main import main

    out = tmp_path / "run.mcap"
    assert main(["sim", "--track", "autocross", "--fault", f"outage:gnss:{START_S:g}:{LENGTH_S:g}", "--quiet",
                 "-o", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    mission = report["mission"]
    assert mission["completed"] and mission["cones_hit"] == 0 and mission["emergency_stops"] == 0, mission
    assert mission["cross_track_rmse_m"] <= 0.25
    assert report["faults"].get("outage.gnss1", 0) >= 10 * LENGTH_S, report["faults"]  # >= 10 Hz fixes dropped
    states = [decode(r.key, r.payload) for r in read_records(out, topics=[keys.STATE.key()])]
    t = [(s.header.stamp - SIM_EPOCH_NS) / 1e9 for s in states]  # the fault's times count from the epoch
    during = [s for s, ts in zip(states, t, strict=True) if START_S + 1.0 < ts < START_S + LENGTH_S - 0.5]
    after = [s for s, ts in zip(states, t, strict=True) if ts > START_S + LENGTH_S + 2.0]
    assert len(during) > 100 and all(s.flags & StateFlags.DEAD_RECKONING for s in during)
    assert after and not any(s.flags & StateFlags.DEAD_RECKONING for s in after)  # GNSS back
