"""The time-alignment facility: measurements wait for the reference stream, bounded, in stamp order."""

from __future__ import annotations

import pytest

from services.runtime.align import AlignError, AlignParams, StampAligner

MS = 1_000_000


def test_released_at_once_when_the_reference_is_ahead():
    a: StampAligner[str] = StampAligner()
    assert not a.advance(100 * MS)
    b = a.offer(50 * MS, "scan")
    assert b.ready == [(50 * MS, "scan")] and not b.rejected and a.waited == 0


def test_waits_until_the_reference_covers_the_stamp():
    a: StampAligner[str] = StampAligner()
    a.advance(40 * MS)
    assert not a.offer(50 * MS, "scan") and len(a) == 1
    assert not a.advance(49 * MS)  # still short of the stamp
    assert a.advance(50 * MS).ready == [(50 * MS, "scan")]  # a state exactly at the stamp covers it
    assert len(a) == 0 and a.waited == 1 and a.released == 1


def test_before_any_reference_everything_waits_then_goes_in_stamp_order():
    a: StampAligner[str] = StampAligner()
    for t, name in ((30, "c"), (10, "a"), (20, "b"), (20, "b2")):  # out of order, a tie
        assert not a.offer(t * MS, name)
    b = a.advance(25 * MS)
    assert [x for _, x in b.ready] == ["a", "b", "b2"]  # ties keep their arrival order
    assert [x for _, x in a.advance(31 * MS).ready] == ["c"]


def test_an_item_older_than_one_released_is_rejected_out_of_order():
    a: StampAligner[str] = StampAligner()
    a.advance(100 * MS)
    a.offer(50 * MS, "x")
    b = a.offer(40 * MS, "late")
    assert b.rejected[0].reason == "out_of_order" and b.rejected[0].item == "late" and not b.ready
    assert a.offer(50 * MS, "same stamp").ready  # equal to the released one is still in order


def test_the_wait_expires_on_measurement_time_not_wall_time():
    a: StampAligner[int] = StampAligner(AlignParams(max_wait_s=0.3, max_queue=100))
    assert not a.offer(0, 0)
    assert not a.offer(300 * MS, 1)  # exactly max_wait later: not yet expired
    b = a.offer(301 * MS, 2)
    assert [(r.stamp, r.reason) for r in b.rejected] == [(0, "wait_expired")]
    assert len(a) == 2


def test_a_full_queue_rejects_the_oldest():
    a: StampAligner[int] = StampAligner(AlignParams(max_wait_s=10.0, max_queue=3))
    rejected = [r for t in range(5) for r in a.offer(t * MS, t).rejected]
    assert [(r.item, r.reason) for r in rejected] == [(0, "queue_full"), (1, "queue_full")]
    assert [x for _, x in a.advance(10 * MS).ready] == [2, 3, 4]


def test_flush_releases_what_is_covered_and_rejects_the_rest():
    a: StampAligner[int] = StampAligner()
    a.offer(10 * MS, 1)
    a.offer(20 * MS, 2)
    a.reference = 15 * MS  # as if advanced without draining (flush drains first)
    b = a.flush()
    assert b.ready == [(10 * MS, 1)] and [(r.item, r.reason) for r in b.rejected] == [(2, "end_of_input")]


def test_same_input_same_output_whatever_the_interleaving():
    """Live, the reference arrives late (after the measurements); offline, in stamp order. Same releases."""
    meas = [(t * 100 * MS, f"scan{t}") for t in range(10)]
    refs = [t * 10 * MS for t in range(1, 101)]

    def run(events):
        a: StampAligner[str] = StampAligner(AlignParams(max_wait_s=0.5))
        ready, rejected = [], []
        for kind, t, x in events:
            b = a.offer(t, x) if kind == "m" else a.advance(t)
            ready += b.ready
            rejected += b.rejected
        b = a.flush()
        return ready + b.ready, rejected + b.rejected

    in_order = sorted([("m", t, x) for t, x in meas] + [("r", t, None) for t in refs], key=lambda e: e[1])
    late = [("m", t, x) for t, x in meas[:3]] + [("r", t, None) for t in refs[:35]] + \
        [e for e in in_order if e[1] > 350 * MS or (e[0] == "m" and e[1] > 200 * MS)]
    ready_a, rej_a = run(in_order)
    ready_b, rej_b = run(late)
    assert ready_a == ready_b == meas and rej_a == rej_b == []


def test_bad_parameters():
    for bad in (dict(max_wait_s=-1.0), dict(max_queue=0)):
        with pytest.raises(AlignError):
            AlignParams(**bad)
