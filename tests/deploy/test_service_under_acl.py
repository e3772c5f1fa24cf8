"""A real `fsd service ins` with its own credentials on the car's router: its data, health and liveliness
reach the laptop and the health check, so the ACL fits the node shell's keys."""

from __future__ import annotations

import json
import socket

from schemas import decode
from services.runtime import healthcheck
from tests.conftest import PY, ROOT, free_port, spawn, stop, wait_for
from tests.deploy.helpers import Inbox


def test_ins_service_publishes_through_the_acl(car_router, login, monkeypatch, tmp_path) -> None:
    ep, passwords = car_router
    udp_port = free_port()
    env = {
        "FSD_ZENOH_CONNECT": ep, "FSD_ZENOH_USER": "ins", "FSD_ZENOH_PASSWORD": passwords["ins"],
        "FSD_CAR_CONFIG": str(ROOT / "deploy" / "car.toml"),
        "FSD_CONFIG_OVERRIDES": json.dumps({"interfaces.vn300.kind": "udp", "interfaces.vn300.udp_port": udp_port}),
    }
    laptop = login("laptop")
    inbox = Inbox(laptop)
    with open(tmp_path / "ins.log", "w") as log:
        proc = spawn([PY, "-m", "services.cli.main", "service", "ins"], env=env, stdout=log, stderr=log)
    try:
        wait_for(lambda: any(k == "fsd/health/ins" for k, _ in inbox.items) or proc.poll() is not None,
                 what="ins health at the laptop")
        assert proc.poll() is None, (tmp_path / "ins.log").read_text()

        datagram = b"\xfa not a VN-300 packet, still raw bytes"
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            def raw_arrived() -> bool:
                s.sendto(datagram, ("127.0.0.1", udp_port))
                return any(k == "fsd/raw/vn300" for k, _ in inbox.items)

            wait_for(raw_arrived, what="fsd/raw/vn300 at the laptop", poll=0.1)
        raw = next(decode(k, p) for k, p in inbox.items if k == "fsd/raw/vn300")
        assert raw.data == datagram

        monkeypatch.setenv("FSD_ZENOH_USER", "recorder")
        monkeypatch.setenv("FSD_ZENOH_PASSWORD", passwords["recorder"])
        assert healthcheck.main(["ins", "--connect", ep]) == healthcheck.ALIVE
    finally:
        assert stop(proc) is not None
    assert proc.returncode == 0, (tmp_path / "ins.log").read_text()
    wait_for(lambda: healthcheck.main(["ins", "--connect", ep]) == healthcheck.MISSING, what="ins token gone")
