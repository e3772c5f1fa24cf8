"""SLAM on a replayed run with the estimator publishing without output delay (issue #18: every scan `no_state`).

The inputs are a recorded run: `fsd sim` of the acceleration track, its states and cones made by the gateway,
ins, estimator (output_delay_s = 0, the car's setting) and lidar cores (services/pipeline/offline.py). They reach
SLAM in the order a live stack delivers them: each state at its stamp, each cones message when the LiDAR is done
with it. Without output delay the states run ahead of the cones by the LiDAR's whole latency, and a state with a
wrong stamp (an estimator that reset after a time jump) used to leave SLAM with one state far from the others.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from schemas import decode, encode, keys
from services.pipeline.offline import run_pipeline
from services.recorder import mcap_io
from services.runtime.carconfig import load
from services.slam.config import SlamConfig
from services.slam.core import SlamCore

ROOT = Path(__file__).resolve().parents[2]
STATE, CONES, POSE = keys.STATE.key(), keys.CONES.key(), keys.SLAM_POSE.key()
NS = 1_000_000_000


@pytest.fixture(scope="module")
def run_inputs(tmp_path_factory) -> tuple[list, list]:
    """(states, cones) of the replayed run: [(stamp, message)] each, in stamp order (stamp = arrival below)."""
    rec = tmp_path_factory.mktemp("slam_replay") / "accel.mcap"
    subprocess.run([sys.executable, "-m", "services.cli.main", "sim", "--track", "acceleration", "--driver", "truth",
                    "--seed", "2", "-o", str(rec), "--quiet"],
                   check=True, cwd=ROOT, timeout=300, stdout=subprocess.DEVNULL)
    cfg = load(None, {"services.estimator.output_delay_s": 0.0})
    done = run_pipeline(mcap_io.read_records(rec), cfg, services=("gateway", "ins", "estimator", "lidar"))
    states = [(r.stamp, decode(r.key, r.payload)) for r in done.records if r.key == STATE]
    cones = [(r.stamp, decode(r.key, r.payload)) for r in done.records if r.key == CONES]
    assert len(states) > 1500 and len(cones) > 75
    return states, cones


def replay(states: list, cones: list, cones_latency_s: float, cfg: SlamConfig | None = None) -> tuple[SlamCore, dict]:
    """SLAM fed in arrival order (each state at its first element, cones `cones_latency_s` after their stamp);
    its poses by stamp."""
    lag = round(cones_latency_s * NS)
    events = sorted([(t, 0, i, STATE) for i, (t, _) in enumerate(states)]
                    + [(t + lag, 1, i, CONES) for i, (t, _) in enumerate(cones)])
    core = SlamCore(cfg)
    poses: dict[int, np.ndarray] = {}
    for _, _, i, key in events:
        msg = (states if key == STATE else cones)[i][1]
        for k, out in core.handle(key, msg):
            if k == POSE:
                poses[out.header.stamp] = out.pose
    for k, out in core.close():
        if k == POSE:
            poses[out.header.stamp] = out.pose
    return core, poses


def test_cones_behind_the_states_get_their_state(run_inputs):
    """Cones 3 s behind the states (a LiDAR that lags on a loaded machine, while the estimator publishes at once):
    every scan still finds its state, and the poses are those of a LiDAR without lag."""
    states, cones = run_inputs
    ref_core, ref = replay(states, cones, 0.05)
    assert ref_core.counts["rejected"] == 0 and len(ref) == len(cones)
    core, poses = replay(states, cones, 3.0)
    assert core.counts["rejected.no_state"] == 0, core.last_error
    assert sorted(poses) == sorted(ref)
    for t, p in ref.items():
        np.testing.assert_allclose(poses[t], p, atol=1e-9)


def test_a_state_with_a_wrong_stamp_does_not_stop_slam(run_inputs):
    """One state stamped 60 s ahead (an estimator that jumped) at 2 s into the run: it is rejected when the next
    state shows the time line did not move on, instead of emptying the buffer and making every later state out
    of order and every later scan `no_state`."""
    states, cones = run_inputs
    i = next(k for k, (t, _) in enumerate(states) if t >= states[0][0] + 2 * NS)
    t_bad, good = states[i]
    bad = decode(STATE, encode(good, STATE))
    bad.header.stamp = t_bad + 60 * NS
    glitched = [*states[:i + 1], (t_bad, bad), *states[i + 1:]]  # it arrives right after its good twin
    _, ref = replay(states, cones, 0.05)
    core, poses = replay(glitched, cones, 0.05)
    assert core.counts["rejected.state_stamp_jump"] == 1 and core.counts["rejected"] == 1, dict(core.counts)
    assert sorted(poses) == sorted(ref) and len([t for t, _ in cones if t > t_bad]) > 50
    for t, p in ref.items():
        np.testing.assert_allclose(poses[t], p, atol=1e-9)


def test_a_second_replay_into_the_running_slam(run_inputs):
    """The run replayed twice into one SLAM (`fsd replay` again into a running stack; an estimator reset after
    a time jump looks the same): the state time line starts again and the second pass gets its poses."""
    states, cones = run_inputs
    span = states[-1][0] - states[0][0] + NS
    second = [(t + span, s) for t, s in states]  # arrival times after the first pass, the stamps those of the run
    events = [*states, *second]
    core = SlamCore()
    poses = []
    lag = round(0.05 * NS)
    order = sorted([(t, 0, s) for t, s in events] + [(t + lag, 1, c) for t, c in cones]
                   + [(t + span + lag, 1, c) for t, c in cones], key=lambda e: (e[0], e[1]))
    for _, kind, msg in order:
        for k, out in core.handle(CONES if kind else STATE, msg):
            if k == POSE:
                poses.append(out)
    assert core.counts["state_timeline_reset"] == 1, (dict(core.counts), core.last_error)
    assert core.counts["rejected"] <= 2, dict(core.counts)  # the scan in flight across the jump at most
    first = {p.header.stamp: p.pose for p in poses[:len(cones)]}
    second = {p.header.stamp: p.pose for p in poses[len(cones):]}
    assert len(first) == len(cones) and len(second) >= len(cones) - 2
    # the second pass maps onto the first one's landmarks: where the car is, as the first pass had it
    err = np.array([np.hypot(*(p[:2] - first[t][:2])) for t, p in second.items()])
    print("second pass vs first: median", np.median(err), "max", err.max())
    assert np.median(err) < 0.3 and err.max() < 1.0
