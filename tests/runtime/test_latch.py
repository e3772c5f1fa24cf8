"""Latched keys: a node started after a one-time publish gets it at start, from the publisher or any node that
received it, the newest stamp first; keys that are not latched are never answered."""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np
import zenoh

from schemas import Header, Message, decode, encode, keys
from schemas.messages import EnuReference, GnssTime
from services.runtime import zsession
from services.runtime.core import GapCounter, Output, ServiceCore
from services.runtime.latch import Latch, fetch, wanted
from services.runtime.node import Node
from tests.conftest import wait_for


def _ref(stamp: int, lat: float = 0.8) -> EnuReference:
    return EnuReference(header=Header(stamp), lat=lat, lon=0.2, alt=100.0, ecef=np.array([4e6, 8e5, 4.9e6]))


class _Once(ServiceCore):
    """Publishes what its source hands it (the node publishes a source's messages)."""

    name = "once"


class _Listener(ServiceCore):
    name = "listener"

    def __init__(self) -> None:
        super().__init__()
        self.got: list[Message] = []
        self.on(keys.ENU_REF, self._on)

    def _on(self, key: str, msg: Message) -> Sequence[Output]:
        self.got.append(msg)
        return ()


def _source(msgs: list[tuple[str, Message]]):
    def run(emit, stop: threading.Event) -> None:
        for key, msg in msgs:
            emit(key, msg)
    return run


def test_a_late_starter_gets_the_one_time_publish_from_any_holder(router: str) -> None:
    sessions = [zsession.open_client(router) for _ in range(3)]
    pub = Node(_Once(), sessions[0], sources=[_source([(keys.ENU_REF.key(), _ref(5))])], name="once")
    first, late = _Listener(), _Listener()
    a, b = Node(first, sessions[1], name="a"), Node(late, sessions[2], name="b")
    try:
        pub.start()
        wait_for(lambda: pub.core.counts["published"] == 1, timeout=5, what="the one-time publish")
        a.start()  # started after it: gets it at start from the publisher's latch
        wait_for(lambda: first.got, timeout=5, what="the latched reference at start")
        assert first.got[0].header.stamp == 5 and first.got[0].lat == 0.8
        pub.stop()
        sessions[0].close()
        b.start()  # the publisher is gone: the node that received it answers
        wait_for(lambda: late.got, timeout=5, what="the reference from a receiver")
        assert late.got[0].header.stamp == 5 and len(late.got) == 1
    finally:
        for n in (a, b):
            n.stop()
        for s in sessions[1:]:
            s.close()


def test_fetch_takes_the_newest_stamp_and_ignores_keys_not_latched(router: str) -> None:
    sessions = [zsession.open_client(router) for _ in range(3)]
    try:
        old, new = Latch(sessions[0]), Latch(sessions[1])
        old.keep(keys.ENU_REF.key(), _encode(_ref(10, lat=0.7)))
        new.keep(keys.ENU_REF.key(), _encode(_ref(20, lat=0.8)))
        new.keep(keys.GNSS_TIME.key(), _encode(GnssTime(header=Header(1), week=1, tow_ns=0, source="can")))
        def answers() -> int:
            return len(list(sessions[2].get(keys.ENU_REF.key(), target=zenoh.QueryTarget.ALL,
                                            consolidation=zenoh.ConsolidationMode.NONE, timeout=1.0)))

        wait_for(lambda: answers() == 2, timeout=5, what="both holders answering")
        got = fetch(sessions[2], wanted([keys.ENU_REF.pattern, keys.GNSS_TIME.pattern, keys.IMU.pattern]))
        assert [k for k, _ in got] == [keys.ENU_REF.key()]
        assert decode(got[0][0], got[0][1]).lat == 0.8
        assert fetch(sessions[2], [keys.GNSS_TIME.key()]) == []  # not latched: never held, never answered
        assert fetch(sessions[2], wanted([keys.RAW_OUSTER_META.pattern])) == []  # no holder: returns at once
        old.close()
        new.close()
    finally:
        for s in sessions:
            s.close()


def _encode(msg: Message) -> bytes:
    key = keys.ENU_REF.key() if isinstance(msg, EnuReference) else keys.GNSS_TIME.key()
    return encode(msg, key)


def test_wanted_picks_the_latched_inputs() -> None:
    assert wanted([keys.RAW_OUSTER_LIDAR.pattern, keys.RAW_OUSTER_META.pattern]) == [keys.RAW_OUSTER_META.pattern]
    assert wanted(["fsd/ref/**"]) == [keys.ENU_REF.pattern]
    assert wanted([keys.STATE.pattern]) == [keys.STATE.pattern]  # the estimator's warm restart
    assert wanted([keys.IMU.pattern, keys.CONES.pattern]) == []


def test_a_publisher_restart_is_not_a_repeat() -> None:
    g = GapCounter()
    for seq in (0, 1, 2, 0, 1, 1, 3):
        g.see("k", seq)
    assert (g.restarts, g.repeats, g.gaps) == (1, 1, 1)


def test_the_recorder_holds_latched_keys_that_no_service_subscribes_to(router: str, tmp_path) -> None:
    from services.recorder.live import LiveRecorder

    sessions = [zsession.open_client(router) for _ in range(3)]
    rec = LiveRecorder(sessions[0], str(tmp_path / "run.mcap"), fsync=False)
    pub = Node(_Once(), sessions[1], sources=[_source([(keys.ENU_REF.key(), _ref(7, lat=0.7))])], name="once")
    try:
        rec.start()
        def recorder_alive() -> bool:
            replies = sessions[1].liveliness().get(keys.ALIVE.format(service="recorder"), timeout=1.0)
            return any(r.ok is not None for r in replies)  # no token yet: no reply, the channel just closes

        wait_for(recorder_alive, timeout=10, what="the recorder's liveliness")
        pub.start()
        wait_for(lambda: rec.received >= 1, timeout=5, what="the recorder received the publish")
        pub.stop()
        sessions[1].close()  # the publisher is gone and nothing else subscribed: the recorder's copy answers
        got = fetch(sessions[2], [keys.ENU_REF.key()], timeout_s=2.0)
        assert [(k, decode(k, p).header.stamp, decode(k, p).lat) for k, p in got] == [(keys.ENU_REF.key(), 7, 0.7)]
    finally:
        rec.stop()
        for s in (sessions[0], sessions[2]):
            s.close()
