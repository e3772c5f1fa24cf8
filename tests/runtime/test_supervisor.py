"""`fsd up`: a SIGKILLed service is restarted within 3 s and shows it; Ctrl-C leaves no orphan."""

from __future__ import annotations

import json
import os
import signal
import subprocess

import psutil

from tests.conftest import PY, free_port, spawn, stop, wait_for


def _status(path) -> dict | None:
    try:
        return {r["service"]: r for r in json.loads(path.read_text())["services"]}
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return None


def test_sigkilled_service_restarts_and_shutdown_leaves_no_orphans(tmp_path) -> None:
    status = tmp_path / "status.json"
    ep = f"tcp/127.0.0.1:{free_port()}"
    sup = spawn([PY, "-m", "services.cli.main", "up", "heartbeat", "--connect", ep, "--quiet",
                 "--status-file", str(status), "--log-dir", str(tmp_path / "logs")], stdout=subprocess.DEVNULL)
    try:
        def healthy() -> dict | None:
            s = _status(status)
            ok = s and s["heartbeat"]["alive"] and s["router"]["alive"] and s["heartbeat"]["out_hz"] is not None
            return s if ok else None

        s = wait_for(healthy, timeout=30, what="heartbeat alive with health")
        pid = s["heartbeat"]["pid"]
        os.kill(pid, signal.SIGKILL)
        import time

        t_kill = time.monotonic()

        def restarted() -> dict | None:
            s = _status(status)
            r = s and s["heartbeat"]
            return s if r and r["alive"] and r["pid"] != pid and r["restarts"] == 1 else None

        s = wait_for(restarted, timeout=10, what="restart", poll=0.02)
        assert time.monotonic() - t_kill < 3.0
        assert s["heartbeat"]["last_exit"] == -signal.SIGKILL
        children = [p.pid for p in psutil.Process(sup.pid).children(recursive=True)]
        assert len(children) >= 2
    finally:
        assert stop(sup, timeout=10) == 0
    for c in children:
        assert not psutil.pid_exists(c) or psutil.Process(c).status() == psutil.STATUS_ZOMBIE, f"orphan {c}"
