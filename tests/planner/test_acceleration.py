"""The acceleration straight from the rule book, fitted to the cones seen: on the built-in layout moved and
turned onto a map frame, with only the near cones seen, a missing colour and a false cone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.enums import ConeColour
from services.planner.acceleration import LENGTH_M, fit_straight
from services.planner.core import PlannerCore, PlannerSettings
from services.sim.track_builtin import builtin_track

HEADING = 0.7  # the straight's direction on the map
ORIGIN = np.array([12.0, -30.0])


def _on_map(xy: np.ndarray) -> np.ndarray:
    c, s = math.cos(HEADING), math.sin(HEADING)
    return ORIGIN + xy @ np.array([[c, s], [-s, c]])


@pytest.fixture(scope="module")
def layout():
    tr = builtin_track("acceleration")
    return _on_map(np.asarray(tr.cones_xy, float)), np.asarray(tr.colours), _on_map(np.array([[-1.3, 0.0]]))[0]


def _seen(xy, colour, car, radius):
    near = np.hypot(*(xy - car).T) < radius
    return xy[near], colour[near]


def test_the_straight_from_the_staging_view(layout) -> None:
    xy, colour, car = layout
    st = fit_straight(*_seen(xy, colour, car, 20.0), car, HEADING + 0.05)  # the car 3 deg off the lane
    start = _on_map(np.array([[-0.25, 0.0]]))[0]  # the start line: its four big orange cones' centre
    assert st is not None and math.hypot(st.x - start[0], st.y - start[1]) < 0.01
    assert abs(st.heading - HEADING) < math.radians(0.2)
    path = st.path(car, 70.0)
    assert np.hypot(*(path[-1] - _on_map(np.array([[LENGTH_M - 0.25 + 70.0, 0.0]]))[0])) < 0.05
    assert np.allclose(np.hypot(*np.diff(path, axis=0).T)[:-1], 1.0)  # every 1 m (the last step to the end)


def test_a_false_cone_and_one_colour_only(layout) -> None:
    xy, colour, car = layout
    sxy, scol = _seen(xy, colour, car, 25.0)
    keep = scol != ConeColour.YELLOW  # the yellow side unseen
    sxy, scol = sxy[keep], scol[keep]
    false = _on_map(np.array([[8.0, 6.0]]))  # a blue cone 4.5 m beside the lane
    st = fit_straight(np.vstack([sxy, false]), np.append(scol, ConeColour.BLUE), car, HEADING - 0.05)
    assert st is not None and abs(st.heading - HEADING) < math.radians(0.3)


def test_no_start_line_no_straight_and_the_start_kept_once_passed(layout) -> None:
    xy, colour, car = layout
    lane = (colour == ConeColour.BLUE) | (colour == ConeColour.YELLOW)
    assert fit_straight(xy[lane], colour[lane], car, HEADING) is None
    first = fit_straight(*_seen(xy, colour, car, 20.0), car, HEADING)
    past = _on_map(np.array([[40.0, 0.0]]))[0]  # the finish line is now the nearest big orange ahead
    again = fit_straight(*_seen(xy, colour, past, 40.0), past, HEADING, np.array([first.x, first.y]))
    assert math.hypot(again.x - first.x, again.y - first.y) < 0.01


def test_the_planner_drives_the_whole_straight_at_speed(layout) -> None:
    """PlannerCore in acceleration: the path reaches past the finish line from the start, and its profile
    accelerates to well above the midline's v_max before braking to rest in the stop area."""
    xy, colour, car = layout
    core = PlannerCore(PlannerSettings(mission="acceleration"))
    core.cones = _seen(xy, colour, car, 20.0)
    path, speed = core.plan_acceleration(np.array([*car, HEADING]), 0.0)
    along = (path - path[0]) @ np.array([math.cos(HEADING), math.sin(HEADING)])
    assert along[-1] > LENGTH_M + 60.0
    assert speed.max() > 30.0 and speed[-1] == 0.0
    at_finish = speed[np.searchsorted(along, LENGTH_M)]
    assert at_finish > 30.0  # no braking before the finish line


def test_a_cone_across_the_exit_lane_ends_the_path_before_it(layout) -> None:
    """Cones closing the exit lane 30 m past the finish: the path stops 2 m before them, not 70 m past."""
    from services.planner.acceleration import blocked_at

    xy, colour, car = layout
    st = fit_straight(*_seen(xy, colour, car, 20.0), car, HEADING)
    closing = _on_map(np.array([[LENGTH_M - 0.25 + 30.0, 0.75], [LENGTH_M - 0.25 + 30.0, -0.75]]))
    false_on_straight = _on_map(np.array([[30.0, 0.2]]))  # before the finish: a false cone, ignored
    at = blocked_at(st, np.vstack([xy, closing, false_on_straight]))
    assert at == pytest.approx(LENGTH_M + 30.0, abs=0.05)
    path = st.path(car, 70.0, at)
    assert float(st.along(path[-1:])[0]) == pytest.approx(LENGTH_M + 28.0, abs=0.05)
    assert blocked_at(st, xy) > LENGTH_M + 100.0  # the built-in layout: its 100 m lane closes at its end


def test_the_finish_is_counted_on_the_straight_not_from_the_map(layout) -> None:
    """The start and finish crossings come from the fitted straight: the finish line's cones need not be in the
    map (at 33 m/s they reach the 1 Hz map after the car passed: no FINISHED, the live run ended in EMERGENCY)."""
    xy, colour, car = layout
    core = PlannerCore(PlannerSettings(mission="acceleration"))
    core.cones = _seen(xy, colour, car, 20.0)  # the start and the first 20 m only
    core.plan_acceleration(np.array([*car, HEADING]), 0.0)
    seen = []
    for s in (-1.0, 0.5, 40.0, LENGTH_M + 0.5, LENGTH_M + 30.0):
        p = _on_map(np.array([[s - 0.25, 0.0]]))[0]
        core._count_straight(np.array([*p, HEADING]))
        seen.append((core.crossings, core.finishing))
    assert seen == [(0, False), (1, False), (1, False), (2, True), (2, True)]
