"""Built-in competition layouts after the FS rules (protocols.md section 5); fixed, deterministic designs.

Blue cones left, yellow right, small orange in entry/exit/stop lanes, big orange at timing lines.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from schemas.enums import ConeColour
from services.sim.racing_line import PathBuilder, heading_curvature, resample, stop_corridor_after
from services.sim.track import (
    STAGING_ACCEL_M,
    STAGING_CLOSED_M,
    STOP_AFTER_FINISH_M,
    SkidpadLayout,
    StopZone,
    TimingLine,
    Track,
)

ACCEL_LENGTH = 75.0
ACCEL_WIDTH = 3.0
ACCEL_STOP_LENGTH = 100.0
SKIDPAD_INNER_D = 15.25
SKIDPAD_OUTER_D = 21.25
SKIDPAD_CENTRES_DIST = 18.25
SKIDPAD_INNER_CONES = 16
SKIDPAD_OUTER_CONES = 13
AUTOCROSS_WIDTH = 3.5
CONE_GAP_MAX = 4.5  # stays below the 5 m rule


class _Cones:
    def __init__(self) -> None:
        self.xy: list[tuple[float, float]] = []
        self.colours: list[int] = []

    def add(self, x: float, y: float, colour: ConeColour) -> None:
        self.xy.append((float(x), float(y)))
        self.colours.append(int(colour))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.xy, dtype=float), np.asarray(self.colours, dtype=np.int8)


def acceleration() -> Track:
    """75 m straight, 3 m wide, cones every 5 m; 100 m stop lane of small orange cones, closed at its end."""
    cones = _Cones()
    h = ACCEL_WIDTH / 2
    for x in np.arange(5.0, ACCEL_LENGTH, 5.0):
        cones.add(x, h, ConeColour.BLUE)
        cones.add(x, -h, ConeColour.YELLOW)
    for x in (0.0, ACCEL_LENGTH):
        for side in (h, -h):
            cones.add(x, side, ConeColour.BIG_ORANGE)
            cones.add(x - 0.5, side, ConeColour.BIG_ORANGE)
    end = ACCEL_LENGTH + ACCEL_STOP_LENGTH
    for x in np.arange(ACCEL_LENGTH + 5.0, end + 0.1, 5.0):
        cones.add(x, h, ConeColour.ORANGE)
        cones.add(x, -h, ConeColour.ORANGE)
    for y in (-0.5, 0.5):
        cones.add(end, y, ConeColour.ORANGE)
    xy, col = cones.arrays()
    zone = StopZone.rectangle((ACCEL_LENGTH, 0.0), 0.0, ACCEL_STOP_LENGTH, ACCEL_WIDTH)
    timing = [TimingLine((0.0, 0.0), 0.0, h), TimingLine((ACCEL_LENGTH, 0.0), 0.0, h)]
    centre = np.array([(-STAGING_ACCEL_M - 5.0, 0.0), (end, 0.0)])
    return Track(
        "acceleration", xy, col, (-STAGING_ACCEL_M, 0.0, 0.0), centre, False, "acceleration", 1, zone, timing
    )


def skidpad() -> Track:
    """Figure eight heading north: right circle centred east of the crossing, left circle west of it."""
    r_in, r_out = SKIDPAD_INNER_D / 2, SKIDPAD_OUTER_D / 2
    d = SKIDPAD_CENTRES_DIST / 2
    cones = _Cones()
    for cx, inner, outer in (
        (d, ConeColour.YELLOW, ConeColour.BLUE),
        (-d, ConeColour.BLUE, ConeColour.YELLOW),
    ):
        towards = math.pi if cx > 0 else 0.0  # direction from this centre to the crossing
        for k in range(SKIDPAD_INNER_CONES):
            a = towards + 2 * math.pi * k / SKIDPAD_INNER_CONES
            cones.add(cx + r_in * math.cos(a), r_in * math.sin(a), inner)
        # outer cones on the 270 degree arc facing away from the crossing
        for k in range(SKIDPAD_OUTER_CONES):
            a = towards + math.radians(45.0 + 270.0 * k / (SKIDPAD_OUTER_CONES - 1))
            cones.add(cx + r_out * math.cos(a), r_out * math.sin(a), outer)
    for x in (-1.65, 1.65):
        for y in (-1.5, 1.5):
            cones.add(x, y, ConeColour.BIG_ORANGE)
    lane = 1.5
    for y in (-10.0, -12.5, -15.0, -17.5):
        cones.add(-lane, y, ConeColour.ORANGE)
        cones.add(lane, y, ConeColour.ORANGE)
    exit_end = 27.0
    for y in np.arange(12.5, exit_end + 0.1, 2.5):
        cones.add(-lane, y, ConeColour.ORANGE)
        cones.add(lane, y, ConeColour.ORANGE)
    for x in (-0.5, 0.5):
        cones.add(x, exit_end, ConeColour.ORANGE)
    xy, col = cones.arrays()
    layout = SkidpadLayout((d, 0.0), (-d, 0.0), d, r_in, r_out, math.pi / 2)
    start = (0.0, -15.0, math.pi / 2)
    zone = StopZone.rectangle((0.0, r_out), math.pi / 2, exit_end - r_out, 2 * lane)
    b = PathBuilder(0.0, start[1], math.pi / 2, ds=0.5)
    centre = b.straight(-start[1]).arc(d, -2 * math.pi).arc(d, 2 * math.pi).straight(exit_end).array()
    return Track(
        "skidpad",
        xy,
        col,
        start,
        centre,
        False,
        "skidpad",
        1,
        zone,
        [TimingLine((0.0, 0.0), math.pi / 2, (r_out - r_in) / 2)],
        layout,
    )


def _autocross_centreline(north: float, closing: float) -> np.ndarray:
    """Closed course, counter-clockwise; `north` and `closing` are the two straights that close the loop."""
    b = PathBuilder(-15.0, 0.0, 0.0)
    b.straight(45.0).arc(12.0, math.pi / 2)
    if north > 0:
        b.straight(north)
    b.slalom(1.5, 10.0, 6).arc(4.75, math.pi).straight(30.0).arc(10.0, -math.pi / 2).straight(40.0)
    b.arc(9.0, math.pi / 2).arc(15.0, -math.pi / 3).arc(15.0, math.pi / 3).arc(20.0, math.pi / 2)
    if closing > 0:
        b.straight(closing)
    return b.array()


def _closure() -> tuple[float, float]:
    end = _autocross_centreline(0.0, 0.0)[-1]
    return float(-end[1]), float(-15.0 - end[0])


def _boundary_cones(cones: _Cones, boundary: np.ndarray, colour: ConeColour, keep_out: np.ndarray) -> None:
    """Cones along a closed boundary from the timing-line marks on (which count as boundary cones); the gap
    shrinks in tight bends (about a third of the local radius)."""
    pts = resample(boundary, 0.1, closed=True)
    pts = np.roll(
        pts, -int(np.argmin(np.hypot(*(pts[:, None] - keep_out[None]).transpose(2, 0, 1)).min(1))), 0
    )
    _, kappa = heading_curvature(pts, closed=True)
    step = np.hypot(*np.diff(np.vstack([pts, pts[:1]]), axis=0).T)
    since = CONE_GAP_MAX
    for p, k, ds in zip(pts, np.abs(kappa), step, strict=True):
        gap = min(CONE_GAP_MAX, max(1.2, 0.35 / max(k, 1e-9)))
        near = np.hypot(*(keep_out - p).T).min()
        if near < 0.9:
            since = near  # the big orange cones there stand in for boundary cones
        elif since >= gap:
            cones.add(p[0], p[1], colour)
            since = 0.0
        since += ds


def _autocross_layout(name: str, discipline: str, laps: int) -> Track:
    north, closing = _closure()
    centre = resample(_autocross_centreline(north, closing), 0.1, closed=True)
    heading, _ = heading_curvature(centre, closed=True)
    normal = np.column_stack([-np.sin(heading), np.cos(heading)])
    h = AUTOCROSS_WIDTH / 2
    cones = _Cones()
    line_marks = np.array([(0.0, h), (1.0, h), (0.0, -h), (1.0, -h)])
    for x, y in line_marks:
        cones.add(x, y, ConeColour.BIG_ORANGE)
    _boundary_cones(cones, centre + h * normal, ConeColour.BLUE, line_marks)
    _boundary_cones(cones, centre - h * normal, ConeColour.YELLOW, line_marks)
    xy, col = cones.arrays()
    zone = stop_corridor_after(centre, (0.5, 0.0), STOP_AFTER_FINISH_M, AUTOCROSS_WIDTH)
    return Track(
        name,
        xy,
        col,
        (-STAGING_CLOSED_M, 0.0, 0.0),
        centre,
        True,
        discipline,
        laps,
        zone,
        [TimingLine((0.5, 0.0), 0.0, h)],
    )


def autocross() -> Track:
    """One lap of the designed course (straights, constant turns, hairpin, slalom, S-bend)."""
    return _autocross_layout("autocross", "autocross", 1)


def trackdrive(laps: int = 10) -> Track:
    """The autocross course driven `laps` times, then a stop within 30 m after the finish line."""
    return _autocross_layout("trackdrive", "trackdrive", laps)


BUILTIN: dict[str, Callable[[], Track]] = {
    "acceleration": acceleration,
    "skidpad": skidpad,
    "autocross": autocross,
    "trackdrive": trackdrive,
}


def builtin_track(name: str) -> Track:
    try:
        return BUILTIN[name]()
    except KeyError:
        raise KeyError(f"unknown built-in track {name!r}; choose one of {sorted(BUILTIN)}") from None
