"""The viewer's link watch (services/viewer/linkwatch.py): stale, live again, downsampled, with real payloads."""

from __future__ import annotations

import math
import time

from schemas import encode, keys
from schemas.codec import Header
from schemas.messages import VehicleState
from services.runtime.health import make_health
from services.viewer.linkwatch import PATH, LinkWatch

S = 1_000_000_000
STATE = keys.STATE.key()


def _state(stamp: int) -> bytes:
    m = VehicleState()
    m.header = Header(stamp=stamp)
    return encode(m, STATE)


def _health(state_hz: float) -> bytes:
    h = make_health("estimator", time.monotonic(), in_rates={}, out_rates={STATE: state_hz}, counts={},
                    latency_p50_ms=math.nan, latency_p99_ms=math.nan, last_error="", details={})
    return encode(h, keys.HEALTH.key(service="estimator"))


def _texts(calls) -> list[str]:
    assert all(c.path == PATH for c in calls)
    return [c.entity.text.as_arrow_array().to_pylist()[0] for c in calls]


def _feed(w: LinkWatch, t0: int, seconds: float, hz: float) -> tuple[int, list[str]]:
    """States at hz for seconds from t0 (monotonic ns = stamp), a check after each: the end, what was said."""
    texts: list[str] = []
    n = int(seconds * hz)
    for i in range(n):
        t = t0 + int(i * S / hz)
        w.seen(STATE, _state(t), t)
        texts += _texts(w.check(t))
    return t0 + int(n * S / hz), texts


def test_a_downsampled_state_is_said_with_both_rates() -> None:
    w = LinkWatch()
    w.seen(keys.HEALTH.key(service="estimator"), _health(200.0), 0)
    _, texts = _feed(w, S, 3.0, 40.0)
    assert texts == ["downsampled: state at 40 Hz of the car's 200 Hz"]
    assert w.downsampled is True


def test_a_full_rate_state_says_nothing() -> None:
    w = LinkWatch()
    w.seen(keys.HEALTH.key(service="estimator"), _health(50.0), 0)
    _, texts = _feed(w, S, 3.0, 50.0)
    assert texts == [] and w.downsampled is False


def test_a_stall_is_stale_after_a_second_then_live_again() -> None:
    w = LinkWatch()
    end, _ = _feed(w, S, 1.0, 50.0)
    assert _texts(w.check(end + S // 2)) == []  # 0.5 s: still fresh
    (stale,) = w.check(end + 3 * S)
    assert _texts([stale])[0].startswith("stale: no state for 3.0 s")
    assert stale.stamp == end + 3 * S  # at "now" on the stamp timeline (stamps = arrival here), not the last state
    assert w.check(end + 4 * S) == []  # said once
    back = end + 5 * S
    w.seen(STATE, _state(back), back)
    assert _texts(w.check(back)) == ["live again: newest state shown"]
    assert not w.stale


def test_a_bad_payload_is_ignored() -> None:
    w = LinkWatch()
    w.seen(STATE, b"\x00garbage", 0)
    assert w.check(10 * S) == []
