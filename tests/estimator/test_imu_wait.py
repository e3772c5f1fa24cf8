"""Live equals replay when the IMU arrives behind the other streams: the ins is one hop more than the gateway,
so live a wheel or Correvit sample stamped after an IMU sample often arrives first (up to ~90 ms on a loaded
2-core machine). The estimator's output ticks wait for the IMU (imu_wait_s), so the states it publishes are
those of the same inputs in stamp order (the offline re-run's), not extrapolations without the IMU sample."""

from __future__ import annotations

import numpy as np
import pytest

from schemas import decode, keys
from services.bench.estimator_drive import DriveSpec, make_drive
from services.bench.estimator_records import GEOMETRY, settings_for, to_records
from services.common.record import Record
from services.estimator.core import STATE_KEY, EstimatorCore

MS = 1_000_000


@pytest.fixture(scope="module")
def drive():
    spec = DriveSpec(duration_s=4.0, t_circle_s=3.0, seed=11)
    return spec, to_records(make_drive(spec), truth=False, ins=False)


def _states(spec: DriveSpec, records: list[Record], imu_wait_s: float) -> tuple[list, EstimatorCore]:
    core = EstimatorCore(settings_for(spec, output_delay_s=0.0, imu_wait_s=imu_wait_s), GEOMETRY)
    out = []
    for r in records:
        out.extend(m for k, m in core.handle(r.key, decode(r.key, r.payload)) if k == STATE_KEY)
    out.extend(m for k, m in core.close() if k == STATE_KEY)
    return out, core


def _imu_behind(records: list[Record], lag_ms: float) -> list[Record]:
    """Arrival order with every IMU sample lag_ms late against the rest (stable for equal arrival times)."""
    imu = keys.IMU.key()
    return sorted(records, key=lambda r: r.stamp + (int(lag_ms * MS) if r.key == imu else 0))


@pytest.mark.parametrize("lag_ms", [3.0, 30.0, 90.0])
def test_imu_behind_the_can_streams_gives_the_stamp_order_states(drive, lag_ms: float) -> None:
    spec, records = drive
    reference, _ = _states(spec, records, 0.1)
    late, core = _states(spec, _imu_behind(records, lag_ms), 0.1)
    assert core.counts["rejected"] == 0
    assert core.counts["late_applied"] == 0  # nothing overtook the IMU: no rewinds either
    by_stamp = {m.header.stamp: m for m in reference}
    # the first tick is the first multiple of the period at or after the first input released: a CAN sample's
    # stamp here, the IMU's in stamp order; from then on every tick is the same state
    assert [m.header.stamp for m in late] == [m.header.stamp for m in reference][-len(late):]
    assert len(late) >= len(reference) - 1 > 700
    for b in late:
        a = by_stamp[b.header.stamp]
        assert a.flags == b.flags and a.newest_age_ns == b.newest_age_ns
        np.testing.assert_allclose(b.x, a.x, atol=1e-9, rtol=0)


def test_without_the_wait_those_states_are_extrapolations(drive) -> None:
    """imu_wait_s = 0 (the old rule): ticks go on with the newest stamp of any stream, before the IMU sample at
    the tick is in; the yaw rate then differs from the stamp-order state's (the test above could fail)."""
    spec, records = drive
    reference, _ = _states(spec, records, 0.0)
    late, core = _states(spec, _imu_behind(records, 30.0), 0.0)
    assert core.counts["late_applied"] > 100
    by_stamp = {m.header.stamp: m for m in reference}
    diff = max(abs(by_stamp[b.header.stamp].x[5] - b.x[5]) for b in late)
    assert diff > 1e-3  # rad/s
    assert sum(b.newest_age_ns > 0 for b in late) > len(late) // 2  # published before the tick's IMU sample


def test_a_dead_imu_holds_the_ticks_only_for_the_wait(drive) -> None:
    """The IMU stops at 2 s: ticks go on once the other streams are imu_wait_s past its last sample."""
    spec, records = drive
    imu = keys.IMU.key()
    cut = records[0].stamp + 2000 * MS
    kept = [r for r in records if r.key != imu or r.stamp < cut]
    states, _ = _states(spec, kept, 0.1)
    newest_in = max(r.stamp for r in kept)
    assert states[-1].header.stamp > newest_in - 10 * MS  # close() publishes to the newest input
    # before close: the last tick published while streaming is within the wait (+ one tick) of the newest input
    core2 = EstimatorCore(settings_for(spec, output_delay_s=0.0, imu_wait_s=0.1), GEOMETRY)
    last = 0
    for r in kept:
        for k, m in core2.handle(r.key, decode(r.key, r.payload)):
            if k == STATE_KEY:
                last = m.header.stamp
    assert newest_in - 110 * MS <= last <= newest_in
    assert last > cut + 1000 * MS  # the ticks went on after the IMU died
