"""Skidpad from the rule book's layout, aligned to the cones the car sees.

The layout (FS Rules, skidpad): two circles whose centres are 18.25 m apart, inner diameter 15.25 m, outer
21.25 m; the car enters through the crossing point between them, drives the right circle twice clockwise, the
left circle twice counter-clockwise, and leaves straight on through the crossing into the stop area. The
driven line is the lane's middle, radius 9.125 m around each centre.

`fit_frame` finds where the layout lies on the map: the crossing at the centre of the big orange cones (the
timing line), the entry direction first from the car towards it, then both refined by least squares of the
blue and yellow cones' distances to the circles they belong to (each cone to the nearer circle, the nearer of
its inner and outer radius; cones more than `OUTLIER_M` off, such as the lane's orange cones, left out).
`Skidpad` keeps the figure eight in that frame and the car's progress along it, monotonic in arc length, since
the eight crosses itself and a nearest-point search alone would jump between the circles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.enums import ConeColour

CENTRE_OFFSET_M = 18.25 / 2  # crossing point -> each circle's centre
INNER_R = 15.25 / 2
OUTER_R = 21.25 / 2
LINE_R = (INNER_R + OUTER_R) / 2  # the driven radius: the lane's middle (= CENTRE_OFFSET_M)
LAPS_PER_CIRCLE = 2
OUTLIER_M = 1.0
DS_M = 0.5


@dataclass(frozen=True, slots=True)
class SkidpadFrame:
    """The layout on the map: the crossing point and the entry direction (the right circle lies to its right)."""

    x: float
    y: float
    heading: float

    def to_map(self, local: np.ndarray) -> np.ndarray:
        """(N, 2) points (right, ahead) of the layout -> map frame."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        return np.stack([self.x + local[:, 0] * s + local[:, 1] * c, self.y - local[:, 0] * c + local[:, 1] * s],
                        axis=1)

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.heading), math.sin(self.heading)
        d = xy - (self.x, self.y)
        return np.stack([d[:, 0] * s - d[:, 1] * c, d[:, 0] * c + d[:, 1] * s], axis=1)


def _residuals(frame: SkidpadFrame, xy: np.ndarray) -> np.ndarray:
    """Each cone's distance to its circle's nearer lane edge [m]."""
    a = frame.to_local(xy)
    centre = np.where(a[:, :1] >= 0.0, CENTRE_OFFSET_M, -CENTRE_OFFSET_M)
    d = np.hypot(a[:, 0] - centre[:, 0], a[:, 1])
    return np.where(np.abs(d - INNER_R) < np.abs(d - OUTER_R), d - INNER_R, d - OUTER_R)


def fit_frame(xy: np.ndarray, colour: np.ndarray, car_xy: np.ndarray, iterations: int = 6) -> SkidpadFrame | None:
    """The layout's frame from the cones seen (module doc); None until the big orange cones are among them."""
    big = xy[colour == ConeColour.BIG_ORANGE]
    if len(big) < 2:
        return None
    cx, cy = (float(v) for v in big.mean(axis=0))
    frame = SkidpadFrame(cx, cy, math.atan2(cy - float(car_xy[1]), cx - float(car_xy[0])))
    lane = xy[(colour == ConeColour.BLUE) | (colour == ConeColour.YELLOW)]
    for _ in range(iterations):
        keep = lane[np.abs(_residuals(frame, lane)) < OUTLIER_M]
        if len(keep) < 4:
            return frame
        p = np.array([frame.x, frame.y, frame.heading])
        r0 = _residuals(frame, keep)
        jac = np.empty((len(keep), 3))
        for j, h in enumerate((1e-4, 1e-4, 1e-5)):
            q = p.copy()
            q[j] += h
            jac[:, j] = (_residuals(SkidpadFrame(*q), keep) - r0) / h
        step = np.linalg.lstsq(jac, -r0, rcond=None)[0]
        frame = SkidpadFrame(*(float(v) for v in p + step))
        if np.abs(step).max() < 1e-4:
            break
    return frame


def figure_eight(entry_m: float, exit_m: float, ds: float = DS_M) -> np.ndarray:
    """The driven line in the layout's frame (right, ahead): entry straight to the crossing, the right circle
    twice clockwise, the left twice counter-clockwise, the exit straight; points every ~`ds`."""
    n_in, n_out = max(2, round(entry_m / ds)), max(2, round(exit_m / ds)) + 1
    entry = np.stack([np.zeros(n_in), np.linspace(-entry_m, 0.0, n_in, endpoint=False)], axis=1)
    n = round(LAPS_PER_CIRCLE * 2 * math.pi * LINE_R / ds)
    t = np.linspace(0.0, LAPS_PER_CIRCLE * 2 * math.pi, n, endpoint=False)
    right = np.stack([CENTRE_OFFSET_M + LINE_R * np.cos(math.pi - t), LINE_R * np.sin(math.pi - t)], axis=1)
    left = np.stack([-CENTRE_OFFSET_M + LINE_R * np.cos(t), LINE_R * np.sin(t)], axis=1)
    out = np.stack([np.zeros(n_out), np.linspace(0.0, exit_m, n_out)], axis=1)
    return np.vstack([entry, right, left, out])


class Skidpad:
    """The figure eight on the map and the car's progress along it."""

    def __init__(self, frame: SkidpadFrame, car_xy: np.ndarray, exit_m: float) -> None:
        self.frame = frame
        entry = max(1.0, -float(frame.to_local(np.asarray(car_xy, float).reshape(1, 2))[0, 1]))
        self.entry_m = entry
        local = figure_eight(entry, exit_m)
        self.xy = frame.to_map(local)
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(self.xy, axis=0).T))])
        self.laps_end_s = entry + 2 * LAPS_PER_CIRCLE * 2 * math.pi * LINE_R  # the last pass of the crossing
        self.i = 0

    def advance(self, car_xy: np.ndarray, back_m: float = 5.0, ahead_m: float = 15.0) -> float:
        """Move the progress to the nearest point within a window around it (never backwards); -> arc length."""
        lo = int(np.searchsorted(self.s, self.s[self.i] - back_m))
        hi = int(np.searchsorted(self.s, self.s[self.i] + ahead_m)) + 1
        j = lo + int(np.argmin(np.hypot(*(self.xy[lo:hi] - car_xy).T)))
        self.i = max(self.i, j)
        return float(self.s[self.i])

    @property
    def finishing(self) -> bool:
        return bool(self.s[self.i] >= self.laps_end_s)

    @property
    def crossings(self) -> int:
        """Passes of the crossing point so far (the entry, then one a lap; 5 when the laps are done)."""
        done = self.s[self.i] - self.entry_m
        return 0 if done < 0 else min(1 + int(done / (2 * math.pi * LINE_R)), 1 + 2 * LAPS_PER_CIRCLE)

    def ahead(self, horizon_m: float) -> np.ndarray:
        """The line from the car's progress point on, `horizon_m` long (to the end of the exit)."""
        end = int(np.searchsorted(self.s, self.s[self.i] + horizon_m)) + 1
        return self.xy[self.i:end]
