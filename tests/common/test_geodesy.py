"""WGS-84 geodesy: known points, round trips, ENU frame (thesis eq. 3.1 to 3.3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.geodesy import (
    WGS84_A,
    WGS84_B,
    WGS84_E2,
    EnuFrame,
    ecef_to_enu_matrix,
    ecef_to_lla,
    lla_to_ecef,
)


def _meridian_radius(lat: float) -> float:
    return WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * math.sin(lat) ** 2) ** 1.5


def test_constants() -> None:
    assert abs(WGS84_B - 6356752.314245) < 1e-6
    assert abs(WGS84_E2 - 6.69437999014e-3) < 1e-14


@pytest.mark.parametrize(
    ("lla", "ecef"),
    [
        ((0.0, 0.0, 0.0), (WGS84_A, 0.0, 0.0)),
        ((0.0, math.pi / 2, 100.0), (0.0, WGS84_A + 100.0, 0.0)),
        ((0.0, math.pi, 0.0), (-WGS84_A, 0.0, 0.0)),
        ((math.pi / 2, 0.0, 0.0), (0.0, 0.0, WGS84_B)),
        ((-math.pi / 2, 1.0, -50.0), (0.0, 0.0, -WGS84_B + 50.0)),
    ],
)
def test_known_points(lla: tuple[float, float, float], ecef: tuple[float, float, float]) -> None:
    np.testing.assert_allclose(lla_to_ecef(*lla), ecef, atol=1e-6)
    back = ecef_to_lla(ecef)
    assert back[0] == pytest.approx(lla[0], abs=1e-12) and back[2] == pytest.approx(lla[2], abs=1e-6)
    if abs(lla[0]) < 1.0:  # longitude is undefined on the polar axis
        assert back[1] == pytest.approx(lla[1], abs=1e-12)


def test_known_city_point() -> None:
    """Hockenheimring-ish point: 49.3278 N, 8.5656 E, 100 m, ECEF checked against the closed form by hand."""
    lat, lon, h = math.radians(49.3278), math.radians(8.5656), 100.0
    n = WGS84_A / math.sqrt(1 - WGS84_E2 * math.sin(lat) ** 2)
    expected = (
        (n + h) * math.cos(lat) * math.cos(lon),
        (n + h) * math.cos(lat) * math.sin(lon),
        (n * (1 - WGS84_E2) + h) * math.sin(lat),
    )
    np.testing.assert_allclose(lla_to_ecef(lat, lon, h), expected, atol=1e-6)
    assert 4.1e6 < expected[0] < 4.2e6 and 4.8e6 < expected[2] < 4.9e6


def test_round_trip_below_a_millimetre() -> None:
    rng = np.random.default_rng(42)
    n = 20_000
    lat = rng.uniform(-math.pi / 2, math.pi / 2, n)
    lon = rng.uniform(-math.pi, math.pi, n)
    alt = rng.uniform(-5_000.0, 500_000.0, n)
    ecef = lla_to_ecef(lat, lon, alt)
    assert ecef.shape == (n, 3)
    lla = ecef_to_lla(ecef)
    err = np.linalg.norm(lla_to_ecef(lla[:, 0], lla[:, 1], lla[:, 2]) - ecef, axis=1)
    assert err.max() < 1e-3
    assert np.abs(lla[:, 2] - alt).max() < 1e-3
    assert np.abs(lla[:, 0] - lat).max() < 1e-3 / WGS84_B


def test_enu_matrix_is_a_rotation_with_up_along_the_normal() -> None:
    lat, lon = math.radians(49.3), math.radians(8.6)
    r = ecef_to_enu_matrix(lat, lon)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(r) == pytest.approx(1.0)
    # Up is the ellipsoid normal: moving 1 m up in height moves (0, 0, 1) in ENU.
    d = lla_to_ecef(lat, lon, 1.0) - lla_to_ecef(lat, lon, 0.0)
    np.testing.assert_allclose(r @ d, [0.0, 0.0, 1.0], atol=1e-9)


def test_point_100_m_north() -> None:
    lat0, lon0, alt0 = math.radians(49.3278), math.radians(8.5656), 100.0
    frame = EnuFrame(lat0, lon0, alt0)
    radius = _meridian_radius(lat0) + alt0  # 100 m of arc along the meridian at the origin's height
    e, n, u = frame.to_enu(lat0 + 100.0 / radius, lon0, alt0)
    assert abs(e) < 1e-9
    assert n == pytest.approx(100.0, abs=1e-4)
    assert u == pytest.approx(-(100.0**2) / (2 * radius), abs=1e-6)  # ~ -0.0008 m: the Earth curves away
    assert -0.0009 < u < -0.0007


def test_point_east_and_origin() -> None:
    lat0, lon0 = math.radians(-33.9), math.radians(151.2)
    frame = EnuFrame(lat0, lon0, 20.0)
    np.testing.assert_allclose(frame.to_enu(lat0, lon0, 20.0), [0.0, 0.0, 0.0], atol=1e-8)
    prime_vertical = WGS84_A / math.sqrt(1 - WGS84_E2 * math.sin(lat0) ** 2)
    dlon = 50.0 / ((prime_vertical + 20.0) * math.cos(lat0))
    e, n, u = frame.to_enu(lat0, lon0 + dlon, 20.0)
    assert e == pytest.approx(50.0, abs=1e-4) and abs(n) < 1e-3 and -0.0003 < u < 0.0


def test_enu_round_trip_vectorised() -> None:
    frame = EnuFrame(math.radians(49.3278), math.radians(8.5656), 100.0)
    rng = np.random.default_rng(3)
    enu = rng.uniform(-2000.0, 2000.0, (500, 3))
    lla = frame.to_lla(enu[:, 0], enu[:, 1], enu[:, 2])
    assert lla.shape == (500, 3)
    back = frame.to_enu(lla[:, 0], lla[:, 1], lla[:, 2])
    assert np.abs(back - enu).max() < 1e-6
    np.testing.assert_allclose(frame.enu_to_ecef(frame.ecef_to_enu(lla_to_ecef(*lla.T))), lla_to_ecef(*lla.T))


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError):
        EnuFrame(2.0, 0.0, 0.0)  # |lat| > pi/2
    with pytest.raises(ValueError):
        EnuFrame(float("nan"), 0.0, 0.0)
    with pytest.raises(ValueError):
        ecef_to_lla([1.0, 2.0])
