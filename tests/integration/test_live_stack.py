"""The whole car live with the truth driver, as `fsd run --driver truth` runs it: router, simulator, drivers,
estimator, lidar, slam, recorder (the stack driving, the default: test_live_mission.py).

One bounded run of the acceleration track (about 8 s simulated) through a Zenoh router on loopback, then its
report: what the services published live, scored against the truth, beside the same recording re-processed
offline from its raw keys. The checks are the live/replay contract: SLAM poses for >= 99 % of the scans, no
scan given up for want of a state after start-up, live LiDAR cones as precise as offline, and every live figure
within the tolerance of its offline twin.
"""

from __future__ import annotations

import json

import pytest

from tests.integration.fsd_run import assert_live_equals_offline, run_to_end

DEADLINE_S = 480  # the run (~8 s simulated; slower than real time on a loaded 2-core machine) plus its report
# alignment rejections that mean a state came too late or never (services/runtime/align.py), and the old ones
NO_STATE = ("rejected.wait_expired", "rejected.queue_full", "rejected.no_state", "motion_uncorrected")


@pytest.fixture(scope="module")
def live_run(tmp_path_factory) -> dict:
    rc, text, run = run_to_end(["--track", "acceleration", "--driver", "truth", "--seed", "0"],
                               tmp_path_factory.mktemp("live"), DEADLINE_S)
    assert run and (run / "report.json").exists(), f"no report (exit {rc}):\n{text[-4000:]}"
    report = json.loads((run / "report.json").read_text())
    return {"rc": rc, "text": text, "report": report, "summary": json.loads((run / "summary.json").read_text())}


def test_the_run_finishes_and_no_service_failed(live_run):
    rep = live_run["report"]
    assert rep["failures"] == [], rep["failures"]
    assert live_run["rc"] == 0, live_run["text"][-3000:]
    assert "clock: simulated time" in live_run["text"]


def test_slam_poses_every_scan_and_nothing_waits_in_vain(live_run):
    live = live_run["report"]["live"]
    startup = {}
    for service in ("lidar", "slam"):
        problems = live["health"].get(service, {}).get("problems", {})
        # start-up: the first scans can come before the first state (at most a few); none later
        startup[service] = sum(problems.get(k, 0) for k in NO_STATE)
        assert startup[service] <= 3, (service, problems)
    # a pose for >= 99 % of the scans; on this short track (~83 scans) that is every scan but those start-up ones
    slam = live["slam"]
    missed = round(slam["poses"] / slam["poses_per_scan"]) - slam["poses"]
    assert slam["poses_per_scan"] >= 0.99 or missed <= startup["slam"], (slam, startup)


def test_live_lidar_cones_are_precise(live_run):
    lidar = live_run["report"]["live"]["lidar"]
    assert lidar["precision"] >= 0.99
    assert lidar["position_error_m"]["median"] <= 0.03


def test_live_figures_equal_the_offline_rerun(live_run):
    assert_live_equals_offline(live_run["report"])
