"""Shared fixtures: free loopback ports, a Zenoh router process, waiting on conditions with deadlines."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from services.runtime.loopback import free_port, port_open

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def wait_for(cond: Callable[[], object], timeout: float = 20.0, what: str = "condition", poll: float = 0.05):
    """Poll cond() until truthy or the deadline passes (then fail with `what`)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def spawn(argv: list[str], env: dict | None = None, **kw) -> subprocess.Popen:
    return subprocess.Popen(argv, env={**os.environ, **(env or {})}, start_new_session=True, **kw)


def stop(proc: subprocess.Popen, timeout: float = 5.0) -> int | None:
    if proc.poll() is None:
        with __import__("contextlib").suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    return proc.returncode


@pytest.fixture
def router() -> Iterator[str]:
    """A Zenoh router process on a free loopback port; yields its endpoint."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = spawn([PY, "-m", "services.runtime.router", "--listen", ep], stdout=subprocess.DEVNULL)
    try:
        wait_for(lambda: port_open(port), what="router port")
        yield ep
    finally:
        stop(proc)
