"""Acceleration from the rule book's layout, aligned to the cones the car sees.

The layout (FS Rules, acceleration): a straight of 75 m from the start line to the finish line, each marked by
big orange cones, lane at least 3 m wide between blue (left) and yellow (right) cones; the stop area follows
the finish line (100 m in the simulator's layout; the car must come to rest in it). The midline through the
cones seen would end where the seen cones end (20-30 m of LiDAR range), so the speed profile would brake for
that horizon all the way; the straight of the rule book runs to the finish line whether or not its far cones
are seen yet.

`fit_straight` finds the straight on the map: its start at the centre of the nearest big orange cones ahead
of the car (the start line), its direction the least-squares line through the lane's cones (blue and yellow
together, their mean lateral offset cancelling; cones more than `OUTLIER_M` off the line left out), refitted
as more of the lane comes into view. The path runs from the car's foot point on that line to `stop_m` past
the finish line, where the speed profile brings the car to rest, or to just before a cone seen in the lane past
the finish (the cones that close the exit lane), if nearer. The rules' exit lane is 100 m; a layout with a
shorter one (EUFS's acceleration.csv: 25 m) needs `acceleration_stop_m` set below it, since the LiDAR sees its
closing cones too late to stop from full speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.enums import ConeColour

LENGTH_M = 75.0  # start line -> finish line
OUTLIER_M = 2.5  # a lane cone farther than this from the fitted line is not the lane's (half width + 1 m)
LINE_GROUP_M = 6.0  # big orange cones within this of each other are one timing line
DS_M = 1.0  # path resolution (as the midline's)
IN_LANE_M = 1.0  # a cone this close to the straight's line is in the lane, not beside it
STOP_BEFORE_M = 2.0  # the path ends this far before a cone in the lane past the finish (the exit lane's end)
MIN_SPREAD_M = 8.0  # the lane's cones span at least this along the straight before they set its direction


@dataclass(frozen=True, slots=True)
class Straight:
    """The start line's centre and the straight's direction on the map."""

    x: float
    y: float
    heading: float

    @property
    def direction(self) -> np.ndarray:
        return np.array([math.cos(self.heading), math.sin(self.heading)])

    def along(self, xy: np.ndarray) -> np.ndarray:
        """Distance of points (N, 2) along the straight from the start line [m]."""
        return (np.asarray(xy, float) - (self.x, self.y)) @ self.direction

    def path(self, car: np.ndarray, stop_m: float, blocked_m: float = math.inf) -> np.ndarray:
        """Points every DS_M on the straight from the car's foot point to stop_m past the finish line, or
        STOP_BEFORE_M before `blocked_m` (along the straight) if that is nearer."""
        s0 = float(self.along(car[None, :])[0])
        end = min(LENGTH_M + stop_m, blocked_m - STOP_BEFORE_M)
        s = np.arange(s0, end, DS_M)
        if len(s) == 0 or end - s[-1] > 1e-6:
            s = np.append(s, end)
        return np.array([self.x, self.y]) + s[:, None] * self.direction


def _start_line(big: np.ndarray, car: np.ndarray, heading: float) -> np.ndarray | None:
    """Centre of the nearest group of big orange cones not behind the car (the start line, then the finish)."""
    ahead = big[(big - car) @ np.array([math.cos(heading), math.sin(heading)]) > -LINE_GROUP_M]
    if len(ahead) == 0:
        return None
    first = ahead[np.argmin(np.hypot(*(ahead - car).T))]
    return ahead[np.hypot(*(ahead - first).T) < LINE_GROUP_M].mean(axis=0)


def _lane_heading(lane: np.ndarray, colour: np.ndarray, origin: np.ndarray, guess: float) -> float:
    """The least-squares direction of the lane's cones ahead of the start line: each side centred on its own
    mean, so that both sides share one direction whatever the width; iterated without outliers. The guess
    until the cones kept reach MIN_SPREAD_M along it."""
    heading = guess
    for _ in range(3):
        d = np.array([math.cos(heading), math.sin(heading)])
        rel = lane - origin
        lateral = rel @ np.array([-d[1], d[0]])
        side = colour == ConeColour.BLUE
        keep = np.zeros(len(rel), bool)
        for sel in (side, ~side):
            if sel.any():
                keep |= sel & (np.abs(lateral - np.median(lateral[sel])) < OUTLIER_M) & (rel @ d > -1.0)
        centred = [rel[keep & sel] - rel[keep & sel].mean(axis=0) for sel in (side, ~side) if (keep & sel).any()]
        pooled = np.vstack(centred) if centred else np.zeros((0, 2))
        if len(pooled) < 3 or np.ptp(pooled @ d) < MIN_SPREAD_M:
            return heading
        _, _, vt = np.linalg.svd(pooled, full_matrices=False)
        axis = vt[0] if vt[0] @ d >= 0 else -vt[0]
        heading = math.atan2(axis[1], axis[0])
    return heading


def fit_straight(xy: np.ndarray, colour: np.ndarray, car: np.ndarray, car_heading: float,
                 start: np.ndarray | None = None) -> Straight | None:
    """The straight from the cones seen (module doc); `start`: the start line found before (kept once passed);
    None until the start line's big orange cones are seen."""
    big = xy[colour == ConeColour.BIG_ORANGE]
    if start is None:
        start = _start_line(big, car, car_heading)
        if start is None:
            return None
    else:  # the same line, as the map refines its cones
        group = big[np.hypot(*(big - start).T) < LINE_GROUP_M] if len(big) else big
        if len(group):
            start = group.mean(axis=0)
    is_lane = (colour == ConeColour.BLUE) | (colour == ConeColour.YELLOW)
    heading = _lane_heading(xy[is_lane], colour[is_lane], start, car_heading)  # the car faces down the straight
    return Straight(float(start[0]), float(start[1]), heading)


def blocked_at(straight: Straight, xy: np.ndarray) -> float:
    """Distance along the straight of the nearest cone seen in the lane past the finish line (the cones that
    close the exit lane), inf if none: the path stops before it whatever the configured stop distance. Before
    the finish a cone in the lane is not the layout's (a false detection) and does not shorten the path."""
    if len(xy) == 0:
        return math.inf
    d = straight.direction
    rel = np.asarray(xy, float) - (straight.x, straight.y)
    along, lateral = rel @ d, rel @ np.array([-d[1], d[0]])
    hit = along[(np.abs(lateral) < IN_LANE_M) & (along > LENGTH_M)]
    return float(hit.min()) if len(hit) else math.inf
