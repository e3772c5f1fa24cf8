"""A crash is a hiccup: one live `fsd run` of the acceleration track, each service SIGKILLed once, 1.3 s apart.

The kill sequence is services.bench.recovery's (`python -m services.bench.recovery` prints the same table), on the
simulator's clock (1.0, 2.3, ... simulated s: the whole sequence inside the ~8.4 s track however slow the machine;
on wall time the last kill could fall at the track's very end): the pids come from the supervisor's status.json,
arrival times from a subscriber on the run's router, simulated time from fsd/clock. Checked: every service is back
(all its output keys) within RECOVERY_SIM_S simulated seconds of its kill, through its warm spare; latched state is
what it carries on with (the lidar its metadata, the ins the run's ENU origin, the gateway its clock fit, the
estimator its last state and filter snapshot, SLAM its map: held by the recorder and the supervisor); and the
report names each outage window with what was lost, leaves them out of its figures and counts, and outside them the
live figures stay within the comparison's tolerance of the offline re-run, except RESTART_COSTS (which the report
flags as worse, honestly). On 2 cores the stack runs at ~0.25-0.5x real time in simulated-time mode: ~60-90 s for
the run and its report.
"""

from __future__ import annotations

import pytest

from services.bench.recovery import EVERY_S, FIRST_S, KILLS, run_chaos

DEADLINE_S = 400
RECOVERY_SIM_S = 1.5  # every output key back within this many simulated seconds of the kill
RECOVERY_WALL_S = 8.0  # and wall seconds, on a loaded 2-core machine (about 0.4-2.5 s measured)
# figures a restart costs: the estimator carries its filter over (state and snapshot) but the outage's gap is
# inflated (velocity, heading) and its IMU samples are lost; SLAM carries its map over, its map figure is a few mm
# and moves by more than the tolerance from run to run; a restarted SLAM core's CPU time per scan is a fresh process's
RESTART_COSTS = ("estimator.position_rmse_m", "estimator.vx_rmse_mps", "estimator.vy_rmse_mps",
                 "estimator.heading_rmse_deg", "estimator.nees_mean", "slam.map_rmse_m",
                 "slam.update_cpu_p50_ms", "slam.update_cpu_p99_ms")
SLAM_UNREGISTERED_COSTS = ("slam.landmarks_false", "slam.pose_rmse_m", "slam.landmarks_missed")


@pytest.fixture(scope="module")
def chaos(tmp_path_factory) -> dict:
    res = run_chaos("acceleration", list(KILLS), every_s=EVERY_S, first_s=FIRST_S,
                    out_dir=tmp_path_factory.mktemp("chaos"), timeout_s=DEADLINE_S)
    assert res["report"] is not None, f"no report (exit {res['rc']}), log {res['log']}"
    return res


def test_every_service_is_killed_once_and_back_within_the_target(chaos) -> None:
    rows = {r["service"]: r for r in chaos["kills"]}
    assert sorted(rows) == sorted(KILLS), chaos["kills"]
    assert chaos["summary"]["restarts"] | {s: 1 for s in KILLS} == chaos["summary"]["restarts"]
    for svc, r in rows.items():
        assert r["warm_spare"], (svc, "restarted cold, not by its warm spare")
        assert r["kill_to_spawn_s"] is not None and r["kill_to_spawn_s"] < 1.0, (svc, r)
        back = {k: v for k, v in r["keys"].items() if not v["slow"]}
        assert back, (svc, "no output before its kill")
        assert r["all_back_sim_s"] is not None and r["all_back_sim_s"] <= RECOVERY_SIM_S, (svc, r["keys"])
        assert r["all_back_wall_s"] <= RECOVERY_WALL_S, (svc, r)


def test_latched_state_carries_a_restarted_service_on(chaos) -> None:
    health = chaos["report"]["live"]["health"]
    for svc in KILLS:
        assert health[svc]["processes"] == 2, (svc, health[svc])
    # the metadata came with the restart (before: thousands of packets rejected until the run's end); a few at the
    # very start of the run are the first process's, whose UDP packets can overtake the one-time publish
    assert health["lidar"]["problems"].get("rejected.no_metadata", 0) <= 20, health["lidar"]["problems"]
    assert health["ins"]["counts"].get("enu_ref_adopted") == 1  # the restarted ins kept the run's origin
    # the restarted estimator took its whole filter (biases too) from the latched snapshot, SLAM its map
    assert health["estimator"]["counts"].get("warm_restart_full") == 1, health["estimator"]["counts"]
    assert health["slam"]["counts"].get("map_restored") == 1, health["slam"]["counts"]
    assert "enu_ref_changed" not in health["estimator"]["problems"]
    assert chaos["report"]["live"]["estimator"]["position_rmse_m"] < 10.0  # one frame: no 70 m jump
    # a cold clock sync needs clock_min_samples (3) PPS pulses, >= 2 s: back sooner, it took its stored fit
    gateway = next(r for r in chaos["kills"] if r["service"] == "gateway")
    assert gateway["all_back_sim_s"] < 1.0, gateway


def test_the_report_names_each_outage_and_judges_the_rest(chaos) -> None:
    rep = chaos["report"]
    windows = rep["outages"]
    named = {w["service"] for w in windows}
    assert set(KILLS) <= named, windows
    for w in windows:
        assert w["duration_s"] > 0 and w["lost"] and all(n >= 0 for n in w["lost"].values()), w
    for svc in KILLS:  # the window of each kill lasts about as long as its recovery (sim seconds)
        row = next(r for r in chaos["kills"] if r["service"] == svc)
        mine = [w for w in windows if w["service"] == svc and w["from_s"] <= row["kill_sim_s"] + 0.5]
        assert mine and min(w["duration_s"] for w in mine) <= RECOVERY_SIM_S + 0.5, (svc, windows)
    assert rep["live"]["counts"]["excluded_s"] > 0
    assert rep["failures"] == [], rep["failures"]
    comp = rep["comparison"]
    costs = RESTART_COSTS
    if rep["live"]["health"]["slam"]["counts"].get("map_restore_unmatched"):
        # a slow restart (a loaded machine: SLAM's outage 1.2 s instead of ~0.4) let the car drive past the kept
        # map: its first scan did not register, the new cones start in the estimator's frame (services/slam/
        # core.py module doc), counted, and the SLAM figures pay for it
        costs += SLAM_UNREGISTERED_COSTS
    worse = [n for n in comp["worse"] if n not in costs]
    assert worse == [], {n: comp["figures"][n] for n in worse}
    for name in ("lidar.precision", "lidar.position_error_median_m", "lidar.recall", "lidar.scans", "slam.poses",
                 "estimator.states", "estimator.yaw_rate_rmse_dps"):
        f = comp["figures"][name]
        assert f["live"] is not None and abs(f["rel_diff"]) <= comp["tolerance"], (name, f)
    assert chaos["rc"] == 0, chaos["log"]
