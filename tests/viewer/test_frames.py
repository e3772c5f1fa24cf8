"""Geometry of the view: pose interpolation, covariance ellipses, the truth frame mapped into the estimator's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.viewer.frames import TruthAlignment, body_to_enu, ellipse
from tests.viewer.conftest import REF_OFFSET, TRUTH_LLA, enu_ref_frame, to_estimator


def test_body_to_enu_rotates_then_translates():
    pts = body_to_enu(np.array([[1.0, 0.0, 0.5], [0.0, 2.0, 0.0]]), (10.0, 20.0, math.pi / 2))
    np.testing.assert_allclose(pts, [[10.0, 21.0, 0.5], [8.0, 20.0, 0.0]], atol=1e-12)


def test_three_sigma_ellipse_lies_on_the_mahalanobis_contour():
    rot = np.array([[math.cos(0.4), -math.sin(0.4)], [math.sin(0.4), math.cos(0.4)]])
    cov = rot @ np.diag([4.0, 0.25]) @ rot.T
    ring = ellipse(np.array([3.0, -1.0]), cov, 3.0, n=72)
    d = ring - [3.0, -1.0]
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d), 9.0, rtol=1e-9)
    assert np.hypot(*d.T).max() == pytest.approx(6.0)  # 3 sigma of the major axis (sigma 2 m)
    np.testing.assert_allclose(ring[0], ring[-1])


def test_truth_alignment_matches_the_geodetic_path():
    align = TruthAlignment(TRUTH_LLA, (enu_ref_frame().lat0, enu_ref_frame().lon0, enu_ref_frame().alt0))
    pts = np.array([[0.0, 0.0], [30.0, -12.0], [-250.0, 400.0]])
    np.testing.assert_allclose(align.xy(pts), to_estimator(pts), atol=1e-6)
    # p_ref sits 5 m east, 3 m north of the truth origin (on its tangent plane: micrometres off the ellipsoid)
    np.testing.assert_allclose(align.xy(pts[:1])[0], -np.array(REF_OFFSET[:2]), atol=1e-4)
    th = align.pose(np.array([30.0, -12.0, 1.0]))[2]
    assert abs(th - 1.0) < 1e-5  # the two tangent planes, 6 m apart, are all but parallel
