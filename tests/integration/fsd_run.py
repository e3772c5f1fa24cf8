"""`fsd run` as the live tests start it: a process group, its output, a deadline after which it is stopped
(SIGINT, as Ctrl-C) and the test fails."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run_to_end(args: list[str], out: Path, deadline_s: float) -> tuple[int, str, Path | None]:
    """(exit status, output, the run folder or None) of `fsd run ARGS --out-dir OUT`."""
    cmd = [sys.executable, "-m", "services.cli.main", "run", *args, "--out-dir", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)
    try:
        text, _ = proc.communicate(timeout=deadline_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGINT)
        text, _ = proc.communicate(timeout=30)
        pytest.fail(f"fsd run {' '.join(args)} did not end within {deadline_s} s:\n{text[-4000:]}")
    runs = sorted(out.iterdir())
    return proc.returncode, text, runs[-1] if runs else None


def assert_live_equals_offline(report: dict) -> None:
    """The report's live/replay contract: no live figure worse than its offline twin beyond the tolerance, the
    key figures present on both sides and within it."""
    comp = report["comparison"]
    figs = comp["figures"]
    # the SLAM core's CPU time per scan: a measure, not a contract (two processes on a 2-core machine: caches)
    worse = [n for n in comp["worse"] if not n.startswith("slam.update")]
    assert worse == [], {n: figs[n] for n in worse}
    for name in ("estimator.position_rmse_m", "estimator.yaw_rate_rmse_dps", "lidar.precision",
                 "lidar.position_error_median_m", "slam.poses_per_scan"):
        f = figs[name]
        assert f["live"] is not None and f["offline"] is not None, name
        assert abs(f["rel_diff"]) <= comp["tolerance"], (name, f)
