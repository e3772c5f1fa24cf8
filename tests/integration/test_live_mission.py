"""The live closed loop, as `fsd run --track acceleration` runs it (the stack is the default driver; the main job
`fsd run` is the same on autocross): router, simulator, drivers, estimator, lidar, slam, planner, control and
recorder as processes; the car drives itself on its own perception through the CAN command path (control ->
fsd/cmd/can -> gateway -> DV_* frames on the fsdloop bus -> the simulated car); then the report, as a user sees
it: live against the offline re-run, and the mission beside the truth driver's.

Bounded: the READY -> go wait shortened to 1 s (rules: 5 s), ~14 s simulated; a few minutes on a loaded 2-core
machine (the simulator runs at ~0.25x real time there), the report included.
"""

from __future__ import annotations

import json
from collections import Counter

import pytest
from mcap.reader import make_reader

from schemas import decode, keys
from services.control.as_state import AsState
from services.recorder import mcap_io
from tests.integration.fsd_run import assert_live_equals_offline, run_to_end

DEADLINE_S = 480  # a failed run is cut off here; a good one ends when the car stands in the stop zone


@pytest.fixture(scope="module")
def mission_run(tmp_path_factory) -> dict:
    rc, text, run = run_to_end(["--track", "acceleration", "--seed", "0",
                                "--set", "services.control.watchdog.ready_min_s=1.0"],
                               tmp_path_factory.mktemp("mission"), DEADLINE_S)
    assert run and (run / "report.json").exists(), f"no report (exit {rc}):\n{text[-4000:]}"
    counts: Counter[str] = Counter()
    states: list[int] = []
    for rec in mcap_io.read_records(run / "run.mcap"):
        counts[rec.key] += 1
        if rec.key == keys.AS_STATUS.key():
            states.append(decode(rec.key, rec.payload).state)
    with open(run / "run.mcap", "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    return {"rc": rc, "text": text, "summary": json.loads((run / "summary.json").read_text()),
            "report": json.loads((run / "report.json").read_text()),
            "counts": counts, "states": states, "meta": meta.get("fsd", {})}


def test_the_car_completes_the_mission_on_its_own(mission_run) -> None:
    s = mission_run["summary"]
    assert mission_run["rc"] == 0, mission_run["text"][-3000:]
    assert s["completed"] is True and s["sim"]["done"] is True, s["sim"]
    assert s["mission"] == "acceleration" and s["driver"] == "stack"
    assert "mission acceleration COMPLETED" in mission_run["text"]
    assert s["restarts"] == {k: 0 for k in s["restarts"]}
    # the car's side: every control cycle's frames arrived, decoded, never late by the command timeout
    sim = s["sim"]
    assert sim["dv.frames"] >= 4 * 50 * 5, sim  # 4 DV frames every 10 ms over >= 5 s simulated
    assert sim["dv.bad"] == 0 and sim["dv.timeouts"] == 0, sim


def test_the_as_went_ready_driving_finished_and_never_emergency(mission_run) -> None:
    # the simulator runs on after the car is done until its AS reports FINISHED: no watchdog trips at the end
    assert mission_run["states"] == [AsState.OFF, AsState.READY, AsState.DRIVING, AsState.FINISHED]
    assert mission_run["summary"]["sim"]["dv.as_state"] == AsState.FINISHED


def test_the_recording_holds_the_loop_and_its_metadata(mission_run) -> None:
    c = mission_run["counts"]
    assert c[keys.PLANNED_PATH.key()] > 20  # 10 Hz
    # each command encoded and written (the control stops before the gateway: at most a cycle's in flight)
    assert c[keys.CAN_TX.key("vehicle")] > 1000
    assert abs(c[keys.CAN_COMMAND.key("vehicle")] - c[keys.CAN_TX.key("vehicle")]) <= 8
    assert c[keys.TRUTH_STATE.key()] > 1000 and c[keys.AS_STATUS.key()] >= 3
    meta = mission_run["meta"]
    assert {k: meta.get(k) for k in ("track", "mission", "driver", "seed")} == {
        "track": "acceleration", "mission": "acceleration", "driver": "stack", "seed": "0"}


def test_the_report_live_equals_offline_and_scores_the_mission(mission_run) -> None:
    """The estimator publishes with no output delay while the car drives on it, yet each state is the offline
    re-run's (its ticks wait for the IMU: services/estimator/reorder.py); the mission block beside the truth
    driver's on the same track and seed."""
    report = mission_run["report"]
    assert report["failures"] == [], report["failures"]
    assert_live_equals_offline(report)
    mission = report["live"]["mission"]
    assert {k: mission[k] for k in ("mission", "driver", "completed", "cones_hit", "emergency_stops")} == {
        "mission": "acceleration", "driver": "stack", "completed": True, "cones_hit": 0, "emergency_stops": 0}
    truth = report["live"]["baselines"]["truth_driver"]
    assert truth["completed"] is True and truth["driver"] == "truth"
    assert mission["lap_times_s"][0] < 1.5 * truth["lap_times_s"][0]
