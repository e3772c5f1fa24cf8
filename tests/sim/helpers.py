"""Shared checks for the simulator tests: run a scenario to its end, cone clearance of the car."""

from __future__ import annotations

import numpy as np

from services.sim.scenario import TruthSample, run_scenario
from services.sim.track import Track
from services.sim.vehicle import VehicleParams
from tests.data_paths import TRACKS_DATA

TRACKS = TRACKS_DATA  # the FS track CSVs (tests/data/tracks)


def drive(
    track: Track, laps: int | None = None, t_max: float = 200.0, every: int = 10
) -> tuple[list[TruthSample], TruthSample]:
    """Run to the end; returns every `every`-th sample and the last one."""
    kept, last = [], None
    for k, smp in enumerate(run_scenario(track, laps, t_max=t_max)):
        if k % every == 0:
            kept.append(smp)
        last = smp
    assert last is not None
    return kept, last


def cone_clearance(track: Track, samples: list[TruthSample], params: VehicleParams) -> float:
    """Smallest distance from the car's centre line (rear to front bumper) to any cone's edge."""
    pose = np.array([(s.x, s.y, s.yaw) for s in samples])
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    a = np.stack([pose[:, 0] + c * params.front_x, pose[:, 1] + s * params.front_x], 1)
    b = np.stack([pose[:, 0] + c * params.rear_x, pose[:, 1] + s * params.rear_x], 1)
    ab = b - a
    cones = track.cones_xy
    t = np.clip(((cones[None] - a[:, None]) * ab[:, None]).sum(-1) / (ab**2).sum(-1)[:, None], 0.0, 1.0)
    q = a[:, None] + t[..., None] * ab[:, None]
    d = np.hypot(*(q - cones[None]).transpose(2, 0, 1)) - track.cone_half_sizes()[None]
    return float(d.min())
