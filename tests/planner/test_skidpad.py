"""Skidpad: the rule book's figure eight fitted to the cones seen (shifted, turned, partial, with a false cone),
and the car's progress along the eight, which crosses itself."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas import Header, encode, keys
from schemas import messages as m
from schemas.enums import ConeColour
from services.planner.core import PlannerCore, PlannerSettings
from services.planner.skidpad import LINE_R, Skidpad, SkidpadFrame, figure_eight, fit_frame
from services.sim.track_builtin import skidpad


def _layout(shift=(0.0, 0.0), turn=0.0) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's skidpad cones (crossing at the origin, entry heading north), moved as a whole."""
    t = skidpad()
    c, s = math.cos(turn), math.sin(turn)
    return t.cones_xy @ np.array([[c, s], [-s, c]]) + shift, t.colours


@pytest.mark.parametrize("shift, turn", [((0.0, 0.0), 0.0), ((3.2, -1.4), 0.21), ((-40.0, 12.0), -2.5)])
def test_the_layout_is_found_where_the_cones_are(shift, turn):
    xy, colour = _layout(shift, turn)
    car = np.array(shift) + 15.0 * np.array([math.sin(turn), -math.cos(turn)])  # 15 m before
    frame = fit_frame(xy, colour, car)
    assert frame is not None
    assert (frame.x, frame.y) == pytest.approx(shift, abs=1e-6)
    assert math.remainder(frame.heading - (math.pi / 2 + turn), 2 * math.pi) == pytest.approx(0.0, abs=1e-6)


def test_partial_cones_a_missing_colour_and_a_false_cone():
    """Only the cones within 20 m of the car at the start, no yellow at all, a false blue cone between the
    circles: the frame still within a few cm and mrad; without the big orange cones: no frame yet."""
    xy, colour = _layout((1.0, 2.0), 0.1)
    car = np.array([1.0, 2.0]) + 15.0 * np.array([math.sin(0.1), -math.cos(0.1)])
    seen = (np.hypot(*(xy - car).T) < 20.0) & (colour != ConeColour.YELLOW)
    xy_s = np.vstack([xy[seen], [[1.5, 2.0 + 4.0]]])
    col_s = np.append(colour[seen], ConeColour.BLUE)
    frame = fit_frame(xy_s, col_s, car)
    assert frame is not None
    assert math.hypot(frame.x - 1.0, frame.y - 2.0) < 0.05
    assert abs(math.remainder(frame.heading - (math.pi / 2 + 0.1), 2 * math.pi)) < 0.01
    assert fit_frame(xy_s[col_s != ConeColour.BIG_ORANGE], col_s[col_s != ConeColour.BIG_ORANGE], car) is None


def test_the_figure_eight_is_two_right_then_two_left_laps():
    line = figure_eight(15.0, 18.0)
    s = np.hypot(*np.diff(line, axis=0).T).sum()
    assert s == pytest.approx(15.0 + 4 * 2 * math.pi * LINE_R + 18.0, rel=2e-3)
    d = np.diff(line, axis=0)
    turn = np.arctan2(d[:, 1], d[:, 0])
    swept = np.unwrap(turn)
    right, left = line[:, 0] > 0.5, line[:, 0] < -0.5
    assert swept[right[1:]].min() < swept[0] - 3.8 * math.pi  # clockwise: about -4 pi in the right circle
    assert np.abs(np.hypot(line[right, 0] - LINE_R, line[right, 1]) - LINE_R).max() < 1e-9
    assert np.abs(np.hypot(line[left, 0] + LINE_R, line[left, 1]) - LINE_R).max() < 1e-9
    assert (swept[-1] - swept[0]) == pytest.approx(0.0, abs=0.05)  # out the way it came in


def test_progress_stays_on_its_circle_through_the_crossing():
    sp = Skidpad(SkidpadFrame(0.0, 0.0, math.pi / 2), np.array([0.0, -15.0]), 18.0)
    circle = 2 * math.pi * LINE_R
    seen = []
    for target in np.arange(0.0, sp.s[-1], 0.4):  # the car drives the line; progress follows, never jumps
        car = sp.xy[int(np.searchsorted(sp.s, target))]
        seen.append(sp.advance(car))
    assert np.all(np.diff(seen) >= 0) and np.max(np.diff(seen)) < 1.0
    assert sp.finishing and sp.crossings == 5
    assert sp.laps_end_s == pytest.approx(15.0 + 4 * circle)


def test_the_planner_drives_the_eight_from_the_map():
    """PlannerCore in skidpad: the map and a state at the start give a path from the car along the entry into
    the right circle, its speed at most sqrt(a_lat R) on the circle."""
    xy, colour = _layout()
    core = PlannerCore(PlannerSettings(mission="skidpad"))
    core.handle(keys.SLAM_MAP.key(), m.ConeMap(header=Header(1), xy=xy, colour=colour.astype(np.uint8)))
    core.handle(keys.SLAM_POSE.key(), m.Pose2D(header=Header(10), pose=np.array([0.0, -15.0, math.pi / 2])))
    out = core.handle(keys.STATE.key(), m.VehicleState(header=Header(10), x=np.array(
        [0.0, -15.0, math.pi / 2, 0.0, 0.0, 0.0])))
    (key, path), = out
    assert key == keys.PLANNED_PATH.key() and not path.finishing and path.crossings == 0
    encode(path, key)  # the schema's types (a numpy bool would not be)
    assert np.allclose(path.xy[0], [0.0, -15.0], atol=1e-9)
    assert np.hypot(*np.diff(path.xy, axis=0).T).sum() == pytest.approx(40.0, abs=0.6)  # horizon_m
    entry, circle = path.xy[path.xy[:, 1] < 0.0], path.xy[path.xy[:, 1] >= 0.0]
    assert np.abs(entry[:, 0]).max() < 1e-9  # straight to the crossing, then the right circle
    assert np.abs(np.hypot(circle[:, 0] - LINE_R, circle[:, 1]) - LINE_R).max() < 1e-9
    on_circle = path.speed[path.xy[:, 1] >= 0.0]
    assert on_circle.max() <= math.sqrt(15.0 * LINE_R) * 1.01 and on_circle[-1] == 0.0  # stops within the horizon
