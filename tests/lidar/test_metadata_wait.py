"""The lidar waits for its sensor metadata instead of rejecting the packets that come before it (issue #18).

In a recording of `fsd run` the first Ouster IMU and lidar packets are logged before fsd/raw/ouster/metadata (the
packets reach the lidar by UDP and are republished at once; the metadata crosses the router from the simulator),
and `fsd replay` republishes in that order. These tests drive the core in such a replay's order, as the live
node does (arrival order, no sorting by stamp), and compare with the metadata first.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from simdrive import simulate

from schemas import Header, decode, encode, keys
from schemas import messages as m
from services.common.record import Record
from services.lidar.core import CONES_KEY, IMU_KEY, LidarCore
from services.lidar.odometry import OdometryParams
from services.lidar.settings import from_config
from services.runtime.carconfig import load

META_KEY = keys.RAW_OUSTER_META.key()
IMU_RAW_KEY = keys.RAW_OUSTER_IMU.key()
IMU_PERIOD_NS = 10_000_000  # the OS1's 100 Hz IMU


@pytest.fixture(scope="module")
def drive():
    """1.5 s of a simulated OS1-64 on autocross with states (motion correction on, as live) and IMU packets."""
    d = simulate("1024x10", seconds=1.5, start_s=1.0, seed=5, state_key="state")
    t0, t1 = d.records[2].stamp, d.records[-1].stamp
    truth = SimpleNamespace(yaw_rate=0.1, ax=0.5, ay=0.0)
    imu = [Record(IMU_RAW_KEY, encode(m.RawPacket(header=Header(t + 50_000, seq=i), source="sim:7503",
                                                  data=d.sim.imu_packet(t, truth), rx_time_ns=t + 50_000),
                                      IMU_RAW_KEY), t + 50_000, t + 50_000, i)
           for i, t in enumerate(range(t0, t1, IMU_PERIOD_NS))]
    d.records = sorted(d.records + imu, key=lambda r: r.stamp)
    return d


def metadata_late(records: list[Record], after: int) -> list[Record]:
    """The records in replay order with the metadata logged after the first `after` Ouster packets."""
    meta = [r for r in records if r.key == META_KEY]
    rest = [r for r in records if r.key != META_KEY]
    ouster = [i for i, r in enumerate(rest) if r.key.startswith("fsd/raw/ouster/")]
    cut = ouster[after]
    return rest[:cut] + meta + rest[cut:]


def replay(records: list[Record], **overrides) -> tuple[LidarCore, dict[str, list]]:
    """The core fed in arrival order (a replay into the live node); its outputs by key, and the core."""
    core = LidarCore(from_config(load(), odometry=OdometryParams(enabled=False), **overrides))
    out: dict[str, list] = {}
    for r in records:
        for key, msg in core.handle(r.key, decode(r.key, r.payload)):
            out.setdefault(key, []).append(msg)
    for key, msg in core.close():
        out.setdefault(key, []).append(msg)
    return core, out


def test_packets_before_the_metadata_wait_for_it(drive):
    first_core, first = replay(drive.records)
    n_imu = sum(r.key == IMU_RAW_KEY for r in drive.records)
    assert first_core.counts["rejected"] == 0 and len(first[IMU_KEY]) == n_imu
    late = metadata_late(drive.records, after=300)  # ~0.4 s of packets: 2 IMU packets are among them at least
    assert sum(r.key == IMU_RAW_KEY for r in late[:late.index(next(r for r in late if r.key == META_KEY))]) >= 2
    core, out = replay(late)
    assert core.counts["rejected"] == 0, core.last_error
    assert core.counts["metadata_wait.released"] == 300
    # the same outputs as with the metadata first: every IMU packet, every scan, the same cones
    assert [x.header.stamp for x in out[IMU_KEY]] == [x.header.stamp for x in first[IMU_KEY]]
    assert len(out[CONES_KEY]) == len(first[CONES_KEY]) == core.scans >= 14
    for a, b in zip(out[CONES_KEY], first[CONES_KEY], strict=True):
        assert a.header.stamp == b.header.stamp
        np.testing.assert_allclose(a.xy, b.xy, atol=1e-9)


def test_a_full_hold_rejects_its_oldest_packets(drive):
    core, out = replay(metadata_late(drive.records, after=300), metadata_wait_packets=100)
    assert len(out[CONES_KEY]) == core.scans
    assert core.counts["rejected.no_metadata"] == 200
    assert core.counts["metadata_wait.released"] == 100
    assert "held longer than 100 packets" in core.last_error
    assert core.scans >= 12  # the scans after the metadata are all there


def test_no_metadata_at_all_is_counted_at_the_end(drive):
    records = [r for r in drive.records if r.key != META_KEY and r.key.startswith("fsd/raw/ouster/")][:500]
    core = LidarCore(from_config(load(), odometry=OdometryParams(enabled=False)))
    for r in records:
        assert core.handle(r.key, decode(r.key, r.payload)) == ()
    assert core.details()["metadata_wait.held"] == 500 and core.counts["rejected"] == 0
    assert core.close() == ()
    assert core.counts["rejected.no_metadata"] == 500 and "end of input" in core.last_error
