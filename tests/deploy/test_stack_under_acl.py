"""The compose stack's sim topology on loopback: `fsd service NAME` for sim, gateway, ins, lidar, estimator and
slam, each with its own user, through the car's router (deploy/zenoh/router.json5). Every key a service says it
publishes (its health's out_rates) reaches the laptop, and the containers' health check passes for each."""

from __future__ import annotations

import json
import subprocess

from schemas import SchemaError, decode
from services.runtime import healthcheck
from tests.conftest import PY, ROOT, free_port, spawn, stop, wait_for
from tests.deploy.helpers import Inbox

STACK = ("sim", "gateway", "ins", "lidar", "estimator", "slam", "planner", "control")
# One output per service that shows its data (not just its health) passed the router; slam's map and pose
# take many scans, so its keys are covered by the published-keys check once it reports them.
SIGNATURE = {"sim": "fsd/truth/state", "gateway": "fsd/raw/can/vehicle", "ins": "fsd/sensor/imu",
             "lidar": "fsd/perception/cones", "estimator": "fsd/state",
             "control": "fsd/control/status"}  # (its commands: refused by the closed allow-list)


def test_sim_stack_publishes_everything_through_the_acl(car_router, login, monkeypatch, tmp_path) -> None:
    ep, passwords = car_router
    overrides = {  # as env/sim.env, on free ports
        "interfaces.vn300.kind": "udp", "interfaces.vn300.udp_port": free_port(),
        "interfaces.canhub.port": free_port(),
        "interfaces.ouster.lidar_port": free_port(), "interfaces.ouster.imu_port": free_port(),
    }
    inbox = Inbox(login("laptop"))
    procs = {}
    try:
        for name in STACK:
            env = {"FSD_ZENOH_CONNECT": ep, "FSD_ZENOH_USER": name, "FSD_ZENOH_PASSWORD": passwords[name],
                   "FSD_CAR_CONFIG": str(ROOT / "deploy" / "car.toml"), "FSD_CONFIG_OVERRIDES": json.dumps(overrides)}
            with open(tmp_path / f"{name}.log", "w") as log:
                procs[name] = spawn([PY, "-m", "services.cli.main", "service", name], env=env, stdout=log,
                                    stderr=subprocess.STDOUT)

        def received() -> set[str]:
            return {k for k, _ in list(inbox.items)}

        def published() -> set[str]:
            """Keys with a non-zero output rate in each service's latest health."""
            latest = {}
            for k, p in list(inbox.items):
                if k.startswith("fsd/health/"):
                    try:
                        latest[k] = decode(k, p)
                    except SchemaError:
                        pass
            return {key for h in latest.values() for key, hz in h.out_rates.items() if hz > 0}

        wanted = {f"fsd/health/{n}" for n in STACK} | set(SIGNATURE.values())

        def up() -> bool:
            dead = [n for n, p in procs.items() if p.poll() is not None]
            assert not dead, f"{dead} exited; missing {sorted(wanted - received())}: " + \
                (tmp_path / f"{dead[0]}.log").read_text()[-2000:]
            return wanted <= received()

        wait_for(up, timeout=40.0, what="every service's health and signature output at the laptop", poll=0.2)
        # the typed streams start once each service is ready (the gateway after its clock sync, the estimator
        # after its first fix): wait until at least 15 keys are published, and all of them seen by the laptop
        wait_for(lambda: len(published()) >= 15 and published() <= received(), timeout=40.0, poll=0.2,
                 what=f"15 published keys, all at the laptop; have {sorted(published())}, "
                      f"missing {sorted(published() - received())}")

        monkeypatch.setenv("FSD_ZENOH_USER", "recorder")
        monkeypatch.setenv("FSD_ZENOH_PASSWORD", passwords["recorder"])
        assert healthcheck.main([*STACK, "--connect", ep]) == healthcheck.ALIVE
    finally:
        for p in procs.values():
            stop(p)
