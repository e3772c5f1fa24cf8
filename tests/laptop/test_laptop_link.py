"""A laptop on a bad pit-lane link does not slow the car (issue #19), on loopback: the car's router with
deploy/zenoh/router.json5 (auth, ACL, the laptop's QoS overwrite and downsampling), the estimator in its
Node, the recorder, a real-time player; a laptop over TLS through the link model (2 MB/s, 50 +- 20 ms) that
stalls for 5 s and is then cut off for 1 s. Against the same car without a laptop: nothing lost in the
recording, the estimator's latency p99 within 10 % plus a noise floor (this machine is 2 shared cores), and
the laptop has fresh, downsampled state again soon after each disturbance."""

from __future__ import annotations

import shutil

import pytest

from services.bench.laptop import Scenario, run_scenario

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not (shutil.which("openssl") and shutil.which("bash")),
                       reason="needs bash and openssl to make the test certificates"),
]
SCENARIO = dict(seconds=12.0, stall_at_s=2.0, stall_s=5.0, disconnect_at_s=8.5, down_s=1.0)
# Two runs of the same car differ by up to ~100 ms at the p99 on this machine's shared 2 cores (measured: 95 vs
# 161 ms, 11 vs 60 ms); a car held back by the stalled link is at ~5,000 ms (`fsd bench laptop --no-laptop-qos`).
# So this guards against blocking; the 10 % comparison itself is `fsd bench laptop --repeat N` on a quiet machine.
NOISE_FLOOR_MS = 250.0


@pytest.fixture(scope="module")
def runs() -> tuple[dict, dict]:
    return run_scenario(Scenario(laptops=0, **SCENARIO)), run_scenario(Scenario(laptops=1, **SCENARIO))


def test_the_recording_loses_nothing_with_or_without_a_laptop(runs) -> None:
    for run in runs:
        car = run["car"]
        assert car["published"] > 10_000
        assert car["recording_lost"] == 0, car["lost_by_key"]
        assert car["recording_seq_gaps"] == 0


def test_the_estimator_is_not_slowed_by_the_laptop(runs) -> None:
    base, with_laptop = (r["car"] for r in runs)
    assert with_laptop["states"] >= 0.95 * base["states"]
    assert with_laptop["latency_p99_ms"] <= 1.1 * base["latency_p99_ms"] + NOISE_FLOOR_MS, (base, with_laptop)
    # a car held back by the stalled link shows it in seconds (the control case of `fsd bench laptop
    # --no-laptop-qos`: p99 ~5 s); no publisher waited anywhere near the stall's length
    assert with_laptop["put_max_ms"] < 1000.0


def test_the_laptop_gets_fresh_downsampled_state_after_a_stall_and_a_disconnect(runs) -> None:
    (lap,) = runs[1]["laptops"]
    assert lap["link"]["resets"] >= 1 and lap["link"]["connections"] >= 2  # it was cut off and came back
    # 200 Hz on the car, downsampled to 50 Hz towards the laptop; what flows below that is what a loaded car
    # produced and the 2 MB/s link carried (40-50 Hz quiet, 11.9 Hz once with the machine under 4x load); above it
    # the router's downsampler lets a few through over the 2 s counted (56.1 Hz once in CI): far from the 200
    assert lap["state_hz_flowing"] is not None and 5.0 < lap["state_hz_flowing"] <= 60.0
    # fresh again after the 5 s stall: 2.2 s on a quiet machine (also at 9fa9645, where this test was written) and
    # 3.7 s once in a loaded CI run; bounded by what the link's buffers and the router's laptop queue can hold, so
    # a laptop stuck on a backlog still fails (the 0.55-0.75 s of docs/benchmarks.md 2026-12-17: see the #19 note)
    assert lap["fresh_after_stall_s"] is not None and lap["fresh_after_stall_s"] < 5.0
    assert lap["fresh_after_return_s"] is not None and lap["fresh_after_return_s"] < 3.0
    assert lap["points"] <= 2.0 * SCENARIO["seconds"] + 2  # 10 Hz on the car, 2 Hz to the laptop
