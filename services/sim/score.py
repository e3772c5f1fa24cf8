"""A mission's figures from the truth (issue #16): cones hit, timing-line crossings and lap times, cross-track
error and peak lateral acceleration, for the fast closed loop (services/sim/closed_loop.py) and for `fsd eval` of a
recording (services/pipeline/mission.py), one computation for both.

Rules: a cone is hit when its base (radius CONE_RADIUS) overlaps the car's footprint (FOOTPRINT, the body frame's
rectangle) at a scored sample (every second one given to `add`: 100 Hz of the truth's 200 Hz); a timing line is
crossed when the body origin passes it forwards (along its heading) within its half width; a lap is the time
between consecutive crossings; the cross-track error is the body origin's distance to the track's centreline while
|v_x| > 1 m/s.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from services.sim.track import TimingLine, Track

CONE_RADIUS = 0.114  # small cone base 228 mm
FOOTPRINT = (-1.55, 0.75, 0.71)  # body frame (origin: the IMU, 0.45 m ahead of the CoG): rear tyres' back edge, front
# wing, half the front track plus half a tyre [m]
MOVING_MPS = 1.0  # the cross-track error counts only above this speed


@dataclass
class LoopResult:
    mission: str
    driver: str
    completed: bool
    cones_hit: int
    emergency_stops: int
    lap_times_s: list[float]
    cross_track_rmse_m: float
    peak_lat_accel_mps2: float
    time_s: float
    perception: str = "ideal (truth state, true cones in view)"
    trace: dict[str, np.ndarray] = field(default_factory=dict, repr=False)  # "t_ns", "x", "y", "vx" as scored

    def summary(self) -> dict:
        return {"mission": self.mission, "driver": self.driver, "completed": self.completed,
                "cones_hit": self.cones_hit, "emergency_stops": self.emergency_stops,
                "lap_times_s": [round(t, 3) for t in self.lap_times_s],
                "cross_track_rmse_m": round(self.cross_track_rmse_m, 4),
                "peak_lat_accel_mps2": round(self.peak_lat_accel_mps2, 3), "time_s": round(self.time_s, 3),
                "perception": self.perception}


def distance_to_polyline(p: np.ndarray, poly: np.ndarray, closed: bool) -> float:
    a = poly if not closed else np.vstack([poly, poly[:1]])
    u, v = a[:-1], a[1:]
    uv = v - u
    t = np.clip(np.einsum("ij,ij->i", p - u, uv) / np.maximum(np.einsum("ij,ij->i", uv, uv), 1e-12), 0, 1)
    q = u + t[:, None] * uv
    return float(np.min(np.hypot(*(q - p).T)))


def crossed(line: TimingLine, a: tuple[float, float], b: tuple[float, float]) -> bool:
    """From a to b over the line forwards, within its half width."""
    if not line.signed_distance(*a) < 0.0 <= line.signed_distance(*b):
        return False
    along = -(b[0] - line.centre[0]) * math.sin(line.heading) + (b[1] - line.centre[1]) * math.cos(line.heading)
    return abs(along) <= line.half_width


class Score:
    """The run's figures from the truth at the body origin (every sample given to `add`): the cones that can be hit,
    the timing lines and the centreline (`closed`: its last point joins its first; fewer than two points: no
    cross-track error). `Score.of(track)`: the track's."""

    def __init__(self, cones_xy: np.ndarray, timing_lines: Sequence[TimingLine], centreline: np.ndarray,
                 closed: bool) -> None:
        self.cones_xy = np.asarray(cones_xy, float).reshape(-1, 2)
        self.timing_lines = list(timing_lines)
        self.centreline = np.asarray(centreline, float).reshape(-1, 2)
        self.closed = closed
        self.hit = np.zeros(len(self.cones_xy), bool)
        self.crossings: list[int] = []
        self.errors: list[float] = []
        self.peak = 0.0
        self._last: tuple[float, float] | None = None
        self._n = 0
        self._trace: list[tuple[int, float, float, float]] = []

    @classmethod
    def of(cls, track: Track, cones_xy: np.ndarray | None = None) -> Score:
        return cls(track.cones_xy if cones_xy is None else cones_xy, track.timing_lines, track.centreline,
                   track.closed)

    def add(self, t_ns: int, x: float, y: float, yaw: float, vx: float, ay: float) -> None:
        if self._last is not None and any(crossed(line, self._last, (x, y)) for line in self.timing_lines):
            self.crossings.append(t_ns)
        self._last = (x, y)
        self.peak = max(self.peak, abs(ay))
        self._trace.append((t_ns, x, y, vx))
        self._n += 1
        if self._n % 2:
            return
        c, s = math.cos(yaw), math.sin(yaw)
        d = self.cones_xy - (x, y)
        lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        rear, front, half = FOOTPRINT
        self.hit |= (lx >= rear - CONE_RADIUS) & (lx <= front + CONE_RADIUS) & (np.abs(ly) <= half + CONE_RADIUS)
        if abs(vx) > MOVING_MPS and len(self.centreline) >= 2:
            self.errors.append(distance_to_polyline(np.array([x, y]), self.centreline, self.closed))

    @property
    def lap_times_s(self) -> list[float]:
        return [(b - a) / 1e9 for a, b in itertools.pairwise(self.crossings)]

    def trace(self) -> dict[str, np.ndarray]:
        a = np.array(self._trace, float).reshape(-1, 4)
        return {"t_ns": a[:, 0].astype(np.int64), "x": a[:, 1], "y": a[:, 2], "vx": a[:, 3]}

    def result(self, mission: str, driver: str, completed: bool, emergencies: int, t_s: float,
               perception: str) -> LoopResult:
        rmse = float(np.sqrt(np.mean(np.square(self.errors)))) if self.errors else math.nan
        return LoopResult(mission, driver, completed, int(self.hit.sum()), emergencies, self.lap_times_s, rmse,
                          self.peak, t_s, perception, self.trace())
