"""The planner's midline and speed profile on partial cone sets: gaps, a missing colour, a false cone."""

from __future__ import annotations

import math

import numpy as np

from schemas.enums import ConeColour
from services.planner.boundaries import midline, resample
from services.planner.speed_profile import SpeedLimits, curvature, speed_profile

B, Y, BIG = ConeColour.BLUE, ConeColour.YELLOW, ConeColour.BIG_ORANGE


def straight(n: int = 8, spacing: float = 4.0, half: float = 1.75) -> tuple[np.ndarray, np.ndarray]:
    xs = np.arange(1, n + 1) * spacing
    xy = np.vstack([np.stack([xs, np.full(n, half)], 1), np.stack([xs, np.full(n, -half)], 1)])
    return xy, np.array([B] * n + [Y] * n)


def arc(radius: float = 15.0, n: int = 12, half: float = 1.75) -> tuple[np.ndarray, np.ndarray]:
    """A left-hand curve from (0, 0) heading +x: centre (0, radius)."""
    a = np.linspace(0.15, 1.6, n)
    inner = np.stack([(radius - half) * np.sin(a), radius - (radius - half) * np.cos(a)], 1)
    outer = np.stack([(radius + half) * np.sin(a), radius - (radius + half) * np.cos(a)], 1)
    return np.vstack([inner, outer]), np.array([B] * n + [Y] * n)


def test_midline_of_a_straight_is_its_centre_in_order():
    xy, c = straight()
    mid = midline(xy, c, np.zeros(2), 0.0)
    assert len(mid) >= 8 and np.all(np.diff(mid[:, 0]) > 0)
    assert np.max(np.abs(mid[:, 1])) < 1e-9


def test_a_gap_of_one_cone_and_a_false_cone_do_not_bend_the_midline():
    xy, c = straight(n=10)
    drop = 4  # a missed blue cone: 8 m between two of them
    xy, c = np.delete(xy, drop, axis=0), np.delete(c, drop)
    xy, c = np.vstack([xy, [[18.0, 9.0]]]), np.append(c, B)  # a false blue cone 7 m off the track
    mid = midline(xy, c, np.zeros(2), 0.0)
    assert mid[-1, 0] > 35.0  # past the gap to the end
    assert np.max(np.abs(mid[:, 1])) < 0.05


def test_one_colour_missing_offsets_the_seen_boundary_inwards():
    xy, c = arc()
    blue_only = c == B
    mid = midline(xy[blue_only], c[blue_only], np.zeros(2), 0.0)
    r = np.hypot(mid[:, 0], mid[:, 1] - 15.0)
    assert len(mid) >= 10 and np.allclose(r, 15.0, atol=0.15)  # the centre line, from the inner edge alone


def test_orange_timing_cones_join_their_side():
    xy, c = straight(n=6)
    xy[[2, 8]] = [[12.0, 1.75], [12.0, -1.75]]
    c[[2, 8]] = BIG  # the timing line's big orange pair in place of a blue and a yellow
    mid = midline(xy, c, np.zeros(2), 0.0)
    assert mid[-1, 0] > 20.0 and np.max(np.abs(mid[:, 1])) < 1e-9


def test_curvature_and_speed_profile_respect_the_limits():
    xy, c = arc(radius=15.0, n=20)
    mid = resample(midline(xy, c, np.zeros(2), 0.0), 1.0)
    k = curvature(mid, closed=False)
    assert np.median(k[2:-2]) == np.float64(np.median(k[2:-2])) and abs(np.median(k[2:-2]) - 1 / 15.0) < 0.004
    lim = SpeedLimits(a_lat=10.0, a_accel=5.0, a_brake=8.0, v_max=30.0)
    v = speed_profile(mid, closed=False, limits=lim, v_start=3.0)
    assert v[0] == 3.0 and v[-1] == 0.0
    assert np.all(v[2:-2] <= math.sqrt(10.0 * 15.0) * 1.05)  # the lateral limit, 12.2 m/s
    ds = np.hypot(*np.diff(mid, axis=0).T)
    dv2 = np.diff(v**2) / (2 * ds)
    assert dv2.max() <= 5.0 + 1e-9 and dv2.min() >= -8.0 - 1e-9  # never beyond the drive or the brakes


def test_a_closed_lap_has_a_periodic_profile():
    a = np.linspace(0, 2 * math.pi, 126, endpoint=False)
    ring = np.stack([20 * np.cos(a), 20 * np.sin(a)], 1)
    v = speed_profile(ring, closed=True, limits=SpeedLimits(a_lat=8.0, v_max=30.0))
    assert np.allclose(v, math.sqrt(8.0 * 20.0), rtol=0.02)
