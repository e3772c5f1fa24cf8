"""`fsd view --connect` as the laptop on a pit-lane link (issue #19, item 4): the car's router (deploy/zenoh/
router.json5: TLS for the laptop, user/password, its QoS and downsampling), a car-side publisher of fsd/state
as the estimator, and the viewer process connected through the link model (services/bench/link_model.py:
50 +- 20 ms, 2 MB/s) that stalls 3 s and later drops the link for 1 s. From the viewer's own recording
(`--save`, rerun's log_time = when the viewer logged a row): within 3 s of the stall's end and of the link's
return it shows a state at most a second old (the newest, not a backlog), and it said so on /log/link ("stale",
then "live again"). Bounded: ~20 s."""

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
from services.bench.link_model import LinkModel, LinkProfile
from services.common.timebase import unix_to_gps_ns
from services.runtime import zsession
from services.runtime.loopback import port_open
from tests.conftest import PY, ROOT, free_port, spawn, stop
from tests.deploy.helpers import DEPLOY, router_config, write_users

PIT_LANE = LinkProfile(delay_s=0.05, jitter_s=0.02, rate_bps=2e6)
STALL_S, DOWN_S = 3.0, 1.0
FRESH_S = 1.0  # a state shown at most this long after it was published is the newest, not a backlog
BACK_WITHIN_S = 3.0  # the bound


def _rows(path) -> dict[str, list[tuple[int, int, object]]]:
    """Per entity: (timeline stamp [unix ns], log_time [unix ns], the row's text or None) from the .rrd."""
    from rerun.chunk import RrdReader

    out: dict[str, list[tuple[int, int, object]]] = {}
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if "stamp" not in names or "log_time" not in names:
            continue
        text = next((n for n in names if n.endswith(":text")), None)
        texts = rb.column(text).to_pylist() if text else [None] * rb.num_rows
        rows = out.setdefault(chunk.entity_path, [])
        for s, lt, tx in zip(rb.column("stamp"), rb.column("log_time"), texts, strict=True):
            rows.append((int(s.value), int(lt.value), tx[0] if isinstance(tx, list) and tx else tx))
    for rows in out.values():
        rows.sort(key=lambda r: r[1])
    return out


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


def _fresh_after(car_rows: list[tuple[int, int, object]], t_ns: int) -> float | None:
    """Seconds from t_ns to the first state the viewer logged after it that was at most FRESH_S old."""
    for stamp, log_time, _ in car_rows:
        if log_time > t_ns and log_time - stamp <= FRESH_S * 1e9:
            return (log_time - t_ns) / 1e9
    return None


def test_the_viewer_shows_the_newest_state_within_3_s_of_a_stall_and_of_the_links_return(car, tmp_path) -> None:
    tls_port, password, ca = car
    out = tmp_path / "laptop.rrd"
    with LinkModel(("127.0.0.1", tls_port), PIT_LANE) as link:
        viewer = spawn([PY, "-m", "services.cli.main", "view", "--connect", f"tls/127.0.0.1:{link.port}", "--user",
                        "laptop", "--password", password, "--tls-ca", str(ca), "--save", str(out),
                        "--duration", "17"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            deadline = time.monotonic() + 20.0
            while link.stats.bytes_down < 20_000:  # the viewer is connected and states flow
                assert viewer.poll() is None, viewer.communicate()[1][-2000:]
                assert time.monotonic() < deadline, "the viewer never received anything"
                time.sleep(0.05)
            time.sleep(2.0)
            link.stall(STALL_S)
            stall_end = time.time_ns() + int(STALL_S * 1e9)
            time.sleep(STALL_S + 4.0)
            link.disconnect(DOWN_S)
            back = time.time_ns() + int(DOWN_S * 1e9)
            stdout, stderr = viewer.communicate(timeout=40)
        finally:
            stop(viewer)
    assert viewer.returncode == 0, stderr[-3000:]
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["rejected"] == 0 and summary["shown"] > 300
    assert link.stats.resets >= 1 and link.stats.connections >= 2  # the link was cut and the viewer came back

    rows = _rows(out)
    car_rows = rows["/world/car"]
    after_stall, after_return = _fresh_after(car_rows, stall_end), _fresh_after(car_rows, back)
    print(json.dumps({"fresh_after_stall_s": after_stall, "fresh_after_return_s": after_return}))  # pytest -s
    assert after_stall is not None and after_stall <= BACK_WITHIN_S, after_stall
    assert after_return is not None and after_return <= BACK_WITHIN_S, after_return
    said = [(lt, text) for _, lt, text in rows["/log/link"]]
    stale = [lt for lt, text in said if str(text).startswith("stale")]
    live = [lt for lt, text in said if str(text).startswith("live again")]
    assert len(stale) >= 2 and len(live) >= 2, said  # once for the stall, once for the cut link
    assert any(stall_end - 1e9 < lt <= stall_end + BACK_WITHIN_S * 1e9 for lt in live), said
    assert any(back < lt <= back + BACK_WITHIN_S * 1e9 for lt in live), said
