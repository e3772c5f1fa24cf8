"""`fsd view --connect` and the Foxglove bridge as the laptop on a pit-lane link (issue #19, item 4): the car's
router (deploy/zenoh/router.json5: TLS for the laptop, user/password, its QoS and downsampling), a car-side
publisher of fsd/state as the estimator (conftest.py), and the viewer connected through the link model
(services/bench/link_model.py: 50 +- 20 ms, 2 MB/s) that stalls 3 s and later drops the link for 1 s. From the
viewer's own recording (`--save`, rerun's log_time = when the viewer logged a row), and from the Foxglove
client's arrival times: within 3 s of the stall's end and of the link's return a state at most a second old is
shown (the newest, not a backlog); the rerun viewer also said so on /log/link ("stale", then "live again").
Bounded: ~20 s each."""

from __future__ import annotations

import json
import subprocess
import threading
import time

from services.bench.link_model import LinkModel, LinkProfile
from services.common.timebase import gps_to_unix_ns
from tests.conftest import PY, ROOT, spawn, stop
from tests.viewer.conftest import read_rrd

PIT_LANE = LinkProfile(delay_s=0.05, jitter_s=0.02, rate_bps=2e6)
STALL_S, DOWN_S = 3.0, 1.0
FRESH_S = 1.0  # a state shown at most this long after it was published is the newest, not a backlog
BACK_WITHIN_S = 3.0  # the bound


def _fresh_after(shown: list[tuple[int, int]], t_ns: int) -> float | None:
    """Seconds from t_ns to the first state shown after it (shown: (stamp, when shown), Unix ns) that was at most
    FRESH_S old."""
    for stamp, at in shown:
        if at > t_ns and at - stamp <= FRESH_S * 1e9:
            return (at - t_ns) / 1e9
    return None


def _stall_then_cut(link: LinkModel, alive) -> tuple[int, int]:
    """Once states flow to the viewer (and `alive()` holds): 2 s, a STALL_S stall, 4 s, a DOWN_S cut; returns
    (the stall's end, the link's return) in Unix ns."""
    deadline = time.monotonic() + 20.0
    while link.stats.bytes_down < 20_000:
        assert alive(), "the viewer ended"
        assert time.monotonic() < deadline, "the viewer never received anything"
        time.sleep(0.05)
    time.sleep(2.0)
    link.stall(STALL_S)
    stall_end = time.time_ns() + int(STALL_S * 1e9)
    time.sleep(STALL_S + 4.0)
    link.disconnect(DOWN_S)
    return stall_end, time.time_ns() + int(DOWN_S * 1e9)


def _assert_fresh(shown: list[tuple[int, int]], stall_end: int, back: int) -> None:
    after_stall, after_return = _fresh_after(shown, stall_end), _fresh_after(shown, back)
    print(json.dumps({"fresh_after_stall_s": after_stall, "fresh_after_return_s": after_return}))  # pytest -s
    assert after_stall is not None and after_stall <= BACK_WITHIN_S, after_stall
    assert after_return is not None and after_return <= BACK_WITHIN_S, after_return


def test_the_viewer_shows_the_newest_state_within_3_s_of_a_stall_and_of_the_links_return(car, tmp_path) -> None:
    tls_port, password, ca = car
    out = tmp_path / "laptop.rrd"
    with LinkModel(("127.0.0.1", tls_port), PIT_LANE) as link:
        viewer = spawn([PY, "-m", "services.cli.main", "view", "--connect", f"tls/127.0.0.1:{link.port}", "--user",
                        "laptop", "--password", password, "--tls-ca", str(ca), "--save", str(out),
                        "--duration", "17"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            stall_end, back = _stall_then_cut(link, lambda: viewer.poll() is None)
            stdout, stderr = viewer.communicate(timeout=40)
        finally:
            stop(viewer)
    assert viewer.returncode == 0, stderr[-3000:]
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["rejected"] == 0 and summary["shown"] > 300
    assert link.stats.resets >= 1 and link.stats.connections >= 2  # the link was cut and the viewer came back

    ents = read_rrd(out)
    car = ents["/world/car"]
    _assert_fresh(sorted(zip(car.stamps, car.log_times, strict=True), key=lambda r: r[1]), stall_end, back)
    link_log = ents["/log/link"]
    texts = link_log.columns[next(k for k in link_log.columns if k.endswith(":text"))]
    said = sorted((lt, text[0] if isinstance(text, list) and text else text)
                  for lt, text in zip(link_log.log_times, texts, strict=True))
    stale = [lt for lt, text in said if str(text).startswith("stale")]
    live = [lt for lt, text in said if str(text).startswith("live again")]
    assert len(stale) >= 2 and len(live) >= 2, said  # once for the stall, once for the cut link
    assert any(stall_end - 1e9 < lt <= stall_end + BACK_WITHIN_S * 1e9 for lt in live), said
    assert any(back < lt <= back + BACK_WITHIN_S * 1e9 for lt in live), said


def test_foxglove_shows_the_newest_state_within_3_s_of_a_stall_and_of_the_links_return(car) -> None:
    """The same link with the Foxglove bridge on the laptop (`fsd foxglove --connect tls/... --tls-ca`, its serve()
    in-process) and a WebSocket client subscribed to /fsd/state: every message's arrival at the client against
    its log time (the state's stamp)."""
    from websockets.sync.client import connect

    from services.foxglove.live import serve
    from services.runtime import carconfig, zsession
    from tests.conftest import wait_for
    from tests.foxglove.client import SUBPROTOCOLS, Client

    tls_port, password, ca = car
    got: list[tuple[int, int]] = []
    with LinkModel(("127.0.0.1", tls_port), PIT_LANE) as link:
        session = zsession.open_client(f"tls/127.0.0.1:{link.port}", timeout_s=10.0, user="laptop",
                                       password=password, tls_ca=str(ca))
        stopping, ready, result = threading.Event(), [], {}
        bridge = threading.Thread(target=lambda: result.update(serve(session, carconfig.load(), stopping, port=0,
                                                                     on_ready=ready.append)), daemon=True)
        bridge.start()
        try:
            url = wait_for(lambda: ready and ready[0], timeout=10, what="the bridge's URL")
            with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=5) as ws:
                client = Client(ws)
                client.subscribe(1, client.channel("/fsd/state", time.monotonic() + 15.0))
                reader = threading.Thread(target=client.messages, args=(1, time.monotonic() + 20.0, got),
                                          daemon=True)
                reader.start()
                stall_end, back = _stall_then_cut(link, bridge.is_alive)
                time.sleep(BACK_WITHIN_S + 1.0)
                reader.join(timeout=20.0)
        finally:
            stopping.set()
            bridge.join(timeout=10)
            session.close()
    assert link.stats.resets >= 1 and link.stats.connections >= 2
    assert len(got) > 300 and result["received"] > 300
    _assert_fresh([(gps_to_unix_ns(log_time), at) for at, log_time in got], stall_end, back)
