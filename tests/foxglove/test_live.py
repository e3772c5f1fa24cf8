"""`fsd foxglove`: samples published on Zenoh reach a Foxglove WebSocket client on 127.0.0.1 (the Foxglove
WebSocket protocol: advertise, subscribe, binary message data), translated as in the file export."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from schemas import encode, keys
from schemas import messages as m
from schemas.codec import Header
from services.foxglove.live import ServeError, serve, start
from services.runtime import zsession
from services.runtime.loopback import free_port
from tests.conftest import wait_for
from tests.foxglove.client import SUBPROTOCOLS, Client

STAMP = 1_464_350_418_123_456_789


def _state() -> bytes:
    s = m.VehicleState(header=Header(STAMP, 0, "enu"), x=np.array([1.5, -2.0, 0.25, 8.0, 0.1, 0.05]),
                       cov=np.eye(6) * 0.01, flags=0, newest_age_ns=0, accel=np.zeros(2))
    return encode(s, keys.STATE.key())


CONES_XY = [[4.0, 1.5], [6.5, -1.5]]


def _cones() -> bytes:
    c = m.Cones(header=Header(STAMP, 0, "body"), xy=np.array(CONES_XY), cov=np.tile(np.eye(2) * 0.01, (2, 1, 1)),
                colour=np.array([1, 2], np.uint8), colour_confidence=np.ones(2, np.float32),
                points=np.full(2, 12, np.uint16))
    return encode(c, keys.CONES.key())


def _protobuf(ch: dict, data: bytes):
    """A protobuf message of an advertised channel, decoded with the schema the server sent (base64
    FileDescriptorSet), as Foxglove does."""
    import base64

    from mcap.records import Schema
    from mcap_protobuf.decoder import DecoderFactory

    schema = Schema(id=1, name=ch["schemaName"], encoding="protobuf", data=base64.b64decode(ch["schema"]))
    return DecoderFactory().decoder_for("protobuf", schema)(data)


def test_live_state_reaches_a_websocket_client(router, config):
    stop = threading.Event()
    ready: list[str] = []
    session = zsession.open_client(router, timeout_s=5)
    pub = zsession.open_client(router, timeout_s=5)
    result: dict = {}

    def run() -> None:
        result.update(serve(session, config, stop, host="127.0.0.1", port=0, on_ready=ready.append))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        url = wait_for(lambda: ready and ready[0], timeout=10, what="the server's URL")
        assert url.startswith("ws://127.0.0.1:")
        deadline = time.monotonic() + 20
        with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=5) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            feeding = threading.Event()

            def publish() -> None:  # until the client has what it waits for (a late joiner misses early samples)
                while not feeding.is_set() and time.monotonic() < deadline:
                    pub.put(keys.STATE.key(), _state())
                    pub.put(keys.CONES.key(), _cones())
                    time.sleep(0.05)

            threading.Thread(target=publish, daemon=True).start()
            try:
                client = Client(ws)
                ch = client.channel("/fsd/state", deadline)
                assert ch["encoding"] == "json" and ch["schemaName"] == "fsd.VehicleState.values"
                client.subscribe(7, ch)
                log_time, data = client.data(7, deadline)
                cones_ch = client.channel("/" + keys.CONES.key(), deadline)
                assert cones_ch["encoding"] == "protobuf" and cones_ch["schemaName"] == "foxglove.SceneUpdate"
                client.subscribe(8, cones_ch)
                cones_time, cones_data = client.data(8, deadline)
            finally:
                feeding.set()
        value = json.loads(data)
        assert log_time == STAMP == value["stamp"]
        assert (value["p_x"], value["p_y"], value["v_x"]) == (1.5, -2.0, 8.0)
        scene = _protobuf(cones_ch, cones_data)
        (entity,) = scene.entities
        assert cones_time == STAMP and entity.frame_id == "body" and entity.id == "detected"
        assert [[c.pose.position.x, c.pose.position.y] for c in entity.cylinders] == CONES_XY
        assert len(entity.spheres) == 2  # the covariance ellipses
    finally:
        stop.set()
        th.join(timeout=5)
        pub.close()
        session.close()
    assert not th.is_alive()
    assert result["received"] > 0 and result["messages"] > 0 and result["port"] == int(url.rsplit(":", 1)[1])


def test_a_taken_port_is_one_line():
    import foxglove

    port = free_port()
    first = start(foxglove.Context(), "127.0.0.1", port)
    try:
        with pytest.raises(ServeError, match=f"127.0.0.1:{port}"):
            start(foxglove.Context(), "127.0.0.1", port)
    finally:
        first.stop()


def test_cli_serves_for_a_duration_and_names_a_missing_router(router, capsys):
    from services.cli.main import main

    assert main(["foxglove", "--connect", router, "--port", "0", "--duration", "0.3"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("foxglove: ws://127.0.0.1:") and json.loads(lines[-1])["dropped"] == 0
    nobody = f"tcp/127.0.0.1:{free_port()}"
    assert main(["foxglove", "--connect", nobody, "--connect-timeout", "0.5", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert nobody in err and len(err.strip().splitlines()) == 1
