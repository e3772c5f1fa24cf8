"""`fsd bench stack` run tiny: 3 s of a simulated acceleration run through the supervised stack at 1x.

Checks the report's shape and that its figures are real: every process used CPU, every service took messages
in and put messages out, the recorder got every raw record, and the end-to-end latencies were measured.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SIM_DEADLINE_S = 240
BENCH_DEADLINE_S = 300  # the stack's start (imports: gtsam, kiss-icp) on a loaded 2-core machine, 3 s of replay
PROCESSES = ("router", "gateway", "ins", "estimator", "lidar", "slam", "recorder")


def _run(cmd: list[str], deadline_s: float) -> str:
    """The command's output; it fails the test when it exits non-zero or runs past its deadline (then killed:
    the bench's supervisor takes its children with it)."""
    try:
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=deadline_s,
                              env=dict(os.environ, PYTHONUNBUFFERED="1"))
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"{cmd[3:5]} did not end within {deadline_s} s:\n{str(e.stdout)[-4000:]}")
    text = done.stdout + done.stderr
    assert done.returncode == 0, text[-4000:]
    return text


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> tuple[dict, str]:
    work = tmp_path_factory.mktemp("stack")
    rec = work / "accel.mcap"
    _run([sys.executable, "-m", "services.cli.main", "sim", "--track", "acceleration", "--driver", "truth",
          "--seed", "1", "-o", str(rec), "--quiet"], SIM_DEADLINE_S)
    out = work / "stack.json"
    text = _run([sys.executable, "-m", "services.cli.main", "bench", "stack", "--recording", str(rec), "--speed", "1",
                 "--seconds", "3", "--work-dir", str(work), "--json", str(out)], BENCH_DEADLINE_S)
    return json.loads(Path(out).read_text()), text


def test_report_has_every_figure(report):
    rep, text = report
    assert "bench stack x1: replayed" in text and "keeps up:" in text  # progress, then the table
    assert set(rep) >= {"recording", "seconds", "cpus", "load_avg_1m", "results"} and rep["seconds"] == 3
    (res,) = rep["results"]
    assert set(res) >= {"speed", "records", "replayed", "data_s", "replay_wall_s", "backlog_s", "drained", "cpu_pct",
                        "cpu_pct_total", "cpu_pct_with_backlog", "cpu_pct_with_backlog_total", "cpu_pct_replayer",
                        "services", "latency", "recorded", "raw_not_recorded", "errors_total", "drops_total",
                        "keeps_up", "restarts"}
    assert res["drained"]  # 3 s of data: every process took all its input before the drain's cap
    assert res["speed"] == 1 and res["replayed"] == res["records"] > 5000  # 3 s of CAN, VN-300, Ouster packets
    assert 2.9 <= res["data_s"] <= 3.01 and res["replay_wall_s"] >= 2.9


def test_cpu_messages_and_latency_are_measured(report):
    (res,) = report[0]["results"]
    assert set(res["cpu_pct"]) == set(PROCESSES)
    assert all(v > 0 for v in res["cpu_pct"].values()), res["cpu_pct"]
    assert res["cpu_pct_total"] == pytest.approx(sum(res["cpu_pct"].values()), abs=0.2)
    assert res["cpu_pct_with_backlog_total"] >= res["cpu_pct_total"] - 0.5
    svc = res["services"]
    assert set(svc) == set(PROCESSES) - {"router"}
    for name in ("gateway", "ins", "estimator", "lidar", "slam"):
        assert svc[name]["in"] > 0 and svc[name]["out"] > 0, (name, svc[name])
        assert isinstance(svc[name]["errors"], int) and isinstance(svc[name]["drops"], int)
        assert svc[name]["handle_ms_p50"] is not None and svc[name]["handle_ms_p50"] > 0
    assert svc["recorder"]["in"] >= res["records"]
    assert res["raw_not_recorded"] == 0
    assert res["recorded"]["fsd/raw/ouster/lidar"] > 1500 and res["recorded"]["fsd/state"] > 300
    lat = res["latency"]
    assert lat["raw_to_state"]["n"] > 300 and lat["raw_to_cones"]["n"] >= 10
    for v in lat.values():
        if v["n"]:
            assert 0 < v["p50_ms"] <= v["p99_ms"] <= v["max_ms"]
    assert res["errors_total"] == sum(s["errors"] for s in svc.values())
