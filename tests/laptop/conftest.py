"""The car's side for the laptop tests that run a viewer over the link: its router (deploy/zenoh/router.json5 with
TLS for the laptop and user/password) and fsd/state at 100 Hz published as the estimator, stamped with the
publish time on the GPS base (so a viewer's arrival time minus the stamp is the state's age)."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import numpy as np
import pytest
import zenoh

from schemas import Header, encode, keys
from schemas import messages as m
from services.common.timebase import unix_to_gps_ns
from services.runtime import zsession
from services.runtime.loopback import port_open
from tests.conftest import PY, free_port, spawn, stop
from tests.deploy.helpers import DEPLOY, router_config, write_users


def _publish(session: zenoh.Session, done: threading.Event) -> None:
    """fsd/state at 100 Hz, stamped with the publish time (GPS base): the viewer's timeline shows it as Unix."""
    pub = session.declare_publisher(keys.STATE.key(), congestion_control=zenoh.CongestionControl.BLOCK)
    i = 0
    while not done.is_set() and i < 10_000:
        t = unix_to_gps_ns(time.time_ns())
        pub.put(encode(m.VehicleState(header=Header(t, i), x=np.array([0.01 * i, 0.0, 0.0, 5.0, 0.0, 0.0]),
                                      cov=np.eye(6) * 0.01, flags=0, newest_age_ns=0, accel=np.zeros(2)),
                       keys.STATE.key()))
        i += 1
        time.sleep(0.01)
    pub.undeclare()


@pytest.fixture
def car(tmp_path):
    """(the laptop's TLS port on the router, the laptop's password, the CA file), with a publisher running."""
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(DEPLOY / "certs" / "make_test_certs.sh"), str(certs)], check=True,
                   capture_output=True, timeout=60)
    passwords = write_users(tmp_path / "users.txt")
    car_port, tls_port = free_port(), free_port()
    cfg = router_config(**{
        "transport/auth/usrpwd/dictionary_file": str(tmp_path / "users.txt"),
        "transport/link/tls/listen_certificate": str(certs / "router.pem"),
        "transport/link/tls/listen_private_key": str(certs / "router-key.pem"),
    })
    (tmp_path / "router.json5").write_text(json.dumps(cfg))
    router = spawn([PY, "-m", "services.runtime.router", "--listen", f"tcp/127.0.0.1:{car_port}", "--listen",
                    f"tls/127.0.0.1:{tls_port}#so_sndbuf=65536", "--config", str(tmp_path / "router.json5")],
                   stdout=subprocess.DEVNULL)
    done = threading.Event()
    session = None
    try:
        deadline = time.monotonic() + 20.0
        while not (port_open(car_port) and port_open(tls_port)):
            assert router.poll() is None and time.monotonic() < deadline, "the router did not start"
            time.sleep(0.05)
        session = zsession.open_client(f"tcp/127.0.0.1:{car_port}", timeout_s=10.0, user="estimator",
                                       password=passwords["estimator"])
        pub = threading.Thread(target=_publish, args=(session, done), daemon=True)
        pub.start()
        yield tls_port, passwords["laptop"], certs / "ca.pem"
    finally:
        done.set()
        time.sleep(0.05)
        if session is not None:
            session.close()
        stop(router)
