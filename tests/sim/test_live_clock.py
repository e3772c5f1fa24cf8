"""The simulated-time mode live: the simulator publishes fsd/clock, and the lidar service (its own process, in
[runtime] clock = "sim") stamps its Ouster packets with it and estimates the sensor's true clock offset from
them, although the simulator runs at half real time."""

from __future__ import annotations

import itertools
import json
import socket
import subprocess
import threading
import time

from schemas import decode, keys
from services.common.timebase import NS_PER_S, unix_to_gps_ns
from services.runtime import carconfig, zsession
from services.runtime.loopback import free_port
from tests.conftest import PY, spawn, stop, wait_for

SIM_SECONDS = 4.0  # simulated time to see before checking (8 s wall at speed 0.5)


def test_sim_clock_is_published_and_the_lidar_stamps_and_estimates_with_it(router: str, tmp_path) -> None:
    overrides = {
        "interfaces.canhub.port": free_port(),
        "interfaces.vn300.kind": "udp",
        "interfaces.vn300.udp_port": free_port(socket.SOCK_DGRAM),
        "interfaces.ouster.lidar_port": free_port(socket.SOCK_DGRAM),
        "interfaces.ouster.imu_port": free_port(socket.SOCK_DGRAM),
        "sim.track": "acceleration",
        "sim.speed": 0.5,  # so that simulated time falls behind the wall clock for sure
        "runtime.clock": "sim",
        "runtime.clock_file": str(tmp_path / "sim.clock"),
    }
    env = {"FSD_CONFIG_OVERRIDES": json.dumps(overrides)}
    cfg = carconfig.load(overrides=overrides)
    off_ns = cfg.get("sim.clocks.ouster_offset_s", float) * NS_PER_S
    drift = cfg.get("sim.clocks.ouster_drift_ppm", float) * 1e-6
    ref_ns = cfg.get("sim.clocks.ouster_ref_gps_s", float) * NS_PER_S

    lock = threading.Lock()
    ticks: list[int] = []
    stamps: list[tuple[int, int, int]] = []  # (raw imu packet stamp, newest tick seen then, wall GPS ns)
    health: list = []

    def on_clock(s) -> None:
        with lock:
            ticks.append(decode(str(s.key_expr), s.payload.to_bytes()).header.stamp)

    def on_imu(s) -> None:
        m = decode(str(s.key_expr), s.payload.to_bytes())
        with lock:
            stamps.append((m.header.stamp, ticks[-1] if ticks else 0, unix_to_gps_ns(time.time_ns())))

    def on_health(s) -> None:
        with lock:
            health.append(decode(str(s.key_expr), s.payload.to_bytes()))

    session = zsession.open_client(router)
    session.declare_subscriber(keys.CLOCK.key(), on_clock)
    session.declare_subscriber(keys.RAW_OUSTER_IMU.key(), on_imu)
    session.declare_subscriber(keys.HEALTH.key(service="lidar"), on_health)
    lidar = spawn([PY, "-m", "services.cli.main", "service", "lidar", "--connect", router], env=env,
                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sim = None
    try:
        wait_for(lambda: list(session.liveliness().get("fsd/alive/lidar", timeout=1.0)), timeout=30,
                 what="the lidar service up")
        sim = spawn([PY, "-m", "services.cli.main", "service", "sim", "--connect", router], env=env,
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

        def estimated():
            with lock:
                if len(ticks) < 2 or ticks[-1] - ticks[0] < SIM_SECONDS * NS_PER_S:
                    return None
                h = health[-1] if health else None
            return h if h and "clock_offset_s" in h.details else None

        h = wait_for(estimated, timeout=45, what=f"{SIM_SECONDS} s of simulated time and a lidar clock estimate")
        with lock:
            tk, st, t_now = list(ticks), list(stamps), ticks[-1]
    finally:
        if sim is not None:
            stop(sim)
        stop(lidar)
        session.close()

    period = 5_000_000
    gaps = [b - a for a, b in itertools.pairwise(tk)]  # every 5 ms (a put may be dropped under congestion)
    assert all(g > 0 and g % period == 0 for g in gaps) and gaps.count(period) > 0.9 * len(gaps)
    assert h.details["sim_time"] == 1.0 and h.details["sim_time.file"] == 1.0
    # the raw packets carry simulated receive stamps: next to the clock, far from the wall clock
    late = [(s, t, w) for s, t, w in st if t and t - tk[0] > 2 * NS_PER_S]
    assert late, "no Ouster IMU packets after 2 s of simulated time"
    assert all(t - 20 * period <= s <= t + 20 * period for s, t, _ in late)
    assert all(w - s > 0.5 * NS_PER_S for s, _, w in late), "stamps follow the wall clock, not the simulator"
    # and the lidar's own "receive" estimation finds the simulated sensor's clock: global - sensor
    true = -(off_ns + drift * (t_now - ref_ns))
    err_ms = (h.details["clock_offset_s"] * NS_PER_S - true) / 1e6
    assert abs(err_ms) < 1.0, f"estimated clock offset off by {err_ms:.3f} ms"
