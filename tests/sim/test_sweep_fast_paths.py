"""The simulator's vectorised sweep paths give the same bytes as the per-packet / per-column ones they replace
(`fsd sim`: same seed, same bytes)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.lidar.ouster_packets import PacketFormat, encode_lidar_packet, encode_lidar_packets
from services.runtime import carconfig
from services.sim.engine import SimEngine
from services.sim.track_builtin import builtin_track


@pytest.mark.parametrize("profile", ["LEGACY", "RNG19_RFL8_SIG16_NIR16", "RNG15_RFL8_NIR8"])
@pytest.mark.parametrize("optional", [True, False], ids=["signal+nir", "defaults"])
def test_batched_packets_are_the_per_packet_bytes(profile: str, optional: bool) -> None:
    fmt = PacketFormat.for_profile(profile, 64, 16, 1024)
    rng = np.random.default_rng(7)
    n = 1024
    ts = np.arange(n, dtype=np.int64) * 97_656 + 1_234_567_890_123
    rng_mm = rng.uniform(-5, 2e6, (64, n))
    rng_mm[0, :5] = [0.5, 1.5, 2.5, -0.5, 1e9]  # rounding halves, saturation
    refl = rng.uniform(-3, 70_000, (64, n))
    extra = {"signal": rng.uniform(0, 70_000, (64, n)), "near_ir": np.rint(refl * 0.5)} if optional else {}
    per_packet = [encode_lidar_packet(fmt, frame_id=9, timestamps=ts[i:i + 16], measurement_ids=np.arange(i, i + 16),
                                      range_mm=rng_mm[:, i:i + 16], reflectivity=refl[:, i:i + 16],
                                      **{k: v[:, i:i + 16] for k, v in extra.items()}) for i in range(0, n, 16)]
    batched = encode_lidar_packets(fmt, frame_id=9, timestamps=ts, measurement_ids=np.arange(n), range_mm=rng_mm,
                                   reflectivity=refl, **extra)
    assert batched == per_packet


def test_vectorised_poses_are_the_scalar_ones() -> None:
    engine = SimEngine(carconfig.load(), builtin_track("acceleration"), seed=0, lidar=False)
    for _ in itertools.islice(engine.emissions(), 5000):  # a few hundred ms of driving
        pass
    for truth in itertools.islice(iter(engine.scenario.step, None), 300):
        engine.lidar_track(truth)
    t = engine.epoch_ns + np.array(engine._pose_t)
    t = np.concatenate([t, np.arange(t[0] - 3_000_000, t[-1] + 3_000_000, 97_657)])  # and beyond both ends
    scalar = np.array([engine._pose_at(int(x)) for x in t])
    assert np.array_equal(engine._poses_at(t), scalar)
