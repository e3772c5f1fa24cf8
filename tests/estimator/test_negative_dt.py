"""Issue #18: "EkfError: predict needs dt >= 0, got -0.0125". A measurement older than the filter's last predict
goes through the history (rewind and replay) or, older than what the history can rewind to, is a counted
`late` rejection: it never reaches predict."""

from __future__ import annotations

import dataclasses

import pytest

from schemas import decode, keys
from services.bench.estimator_drive import NS, T0_NS, DriveSpec, feed, filter_config, make_drive
from services.bench.estimator_records import GEOMETRY, settings_for, to_records
from services.common.record import Record
from services.estimator.core import STATE_KEY, EstimatorCore
from services.estimator.fusion import FusionCore

MS = 1_000_000


def test_a_sample_older_than_a_finalised_history_is_late_not_a_backward_predict() -> None:
    """The reproduction: finalise() made the newest event the history's base, but the window still admitted an
    IMU sample 12.5 ms older, which was then predicted to from the base: dt = -0.0125 s."""
    spec = DriveSpec(duration_s=2.0, seed=5)
    drive = make_drive(spec)
    core = FusionCore(filter_config(spec))
    for e in drive.events:
        feed(core, e)
    core.finalise()
    before = core.estimate()
    newest = drive.events[-1][1]
    old = next(e for e in reversed(drive.events) if e[0] == "imu" and e[1] <= newest - 12 * MS)
    assert not core.add_imu(old[1] + 1, old[2], old[3])  # not a duplicate: 1 ns off a sample
    assert core.last_rejection == "late_rejected"
    after = core.estimate()
    assert after.stamp_ns == before.stamp_ns and (after.x == before.x).all()
    assert core.counters()["imu"]["late_rejected"] == 1


@pytest.fixture(scope="module")
def drive_records():
    spec = DriveSpec(duration_s=4.0, t_circle_s=3.0, seed=7)
    return spec, to_records(make_drive(spec), truth=False, ins=False)


def _run(core: EstimatorCore, records: list[Record]) -> list:
    out = []
    for r in records:
        if core.handler_for(r.key) is not None:
            out.extend(m for k, m in core.handle(r.key, decode(r.key, r.payload)) if k == STATE_KEY)
    out.extend(m for k, m in core.close() if k == STATE_KEY)
    return out


@pytest.mark.parametrize("age_ms", [12.5, 300.0, 700.0])
def test_with_no_output_delay_a_sample_older_than_the_released_ones_is_rewound_or_late(drive_records,
                                                                                       age_ms: float) -> None:
    """output_delay_s = 0: an IMU sample and a Correvit sample `age_ms` older than what was released (the
    filter predicted past them) are applied at their stamps through the history, or counted late beyond it."""
    spec, records = drive_records
    key = keys.IMU.key()
    ordered = EstimatorCore(settings_for(spec, output_delay_s=0.0), GEOMETRY)
    reference = _run(ordered, records)
    held = [i for i, r in enumerate(records) if r.key in (key, keys.CORREVIT.key()) and r.stamp > T0_NS + 2 * NS][:2]
    late = [records[i] for i in held]
    rest = [r for i, r in enumerate(records) if i not in held]
    at = next(j for j, r in enumerate(rest) if r.stamp > late[-1].stamp + int(age_ms * MS))
    core = EstimatorCore(settings_for(spec, output_delay_s=0.0), GEOMETRY)
    out = _run(core, [*rest[:at], *late, *rest[at:]])
    assert core.counts["handler_errors"] == 0 and len(out) == len(reference)
    if age_ms < 500:  # within history_s = 0.5 s: applied where it belongs, the last state as in order
        assert core.counts["late_applied"] == 2 and core.counts["rejected"] == 0
        assert abs(out[-1].x - reference[-1].x).max() < 1e-4  # (the Correvit as the wheels saw it moved)
    else:
        assert core.counts["rejected.imu.late"] == 1 and core.counts["rejected.correvit.late"] == 1


def test_after_a_warm_restart_a_sample_older_than_the_seed_is_late(drive_records) -> None:
    """A restart seeds the filter at its last state; a sample before that stamp (within history_s of the newest)
    cannot be rewound to: counted late, never predicted to."""
    spec, records = drive_records
    first = EstimatorCore(settings_for(spec), GEOMETRY)
    states = _run(first, [r for r in records if r.stamp <= T0_NS + 2 * NS])
    last = states[-1]
    after = [r for r in records if r.stamp > last.header.stamp + 100 * MS]
    old = next(r for r in records if r.key == keys.IMU.key() and r.stamp > last.header.stamp - 13 * MS)
    core = EstimatorCore(settings_for(spec), GEOMETRY)
    core.handle(STATE_KEY, last)
    out = _run(core, [*after[:50], dataclasses.replace(old), *after[50:]])
    assert core.counts["warm_restart"] == 1 and core.counts["handler_errors"] == 0
    assert core.counts["rejected.imu.late_rejected"] == 1 and len(out) > 100
