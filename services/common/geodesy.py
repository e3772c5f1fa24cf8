"""WGS-84 geodesy: geodetic <-> ECEF <-> local East-North-Up (thesis eq. 3.1 to 3.3).

Angles in radians, lengths in metres. Functions take scalars or numpy arrays (broadcast) and put the three
coordinates on the last axis of the result.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  # second eccentricity squared

Array = NDArray[np.float64]


def lla_to_ecef(lat: ArrayLike, lon: ArrayLike, alt: ArrayLike) -> Array:
    """Geodetic latitude, longitude (rad) and ellipsoidal height (m) -> ECEF (..., 3) in m."""
    lat, lon, alt = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (lat, lon, alt)))
    sin_lat, cos_lat = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)  # prime vertical radius of curvature
    return np.stack(
        [
            (n + alt) * cos_lat * np.cos(lon),
            (n + alt) * cos_lat * np.sin(lon),
            (n * (1.0 - WGS84_E2) + alt) * sin_lat,
        ],
        axis=-1,
    )


def ecef_to_lla(ecef: ArrayLike) -> Array:
    """ECEF (..., 3) in m -> (..., 3) of latitude, longitude (rad), ellipsoidal height (m).

    Bowring's parametric-latitude formula, refined twice: error far below a millimetre from the centre of
    the Earth out to orbit heights; exact at the poles (height from the stable p cos + z sin form).
    """
    p3 = np.asarray(ecef, dtype=np.float64)
    if p3.shape[-1:] != (3,):
        raise ValueError(f"ECEF points need 3 coordinates on the last axis, got shape {p3.shape}")
    x, y, z = p3[..., 0], p3[..., 1], p3[..., 2]
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    beta = np.arctan2(z * WGS84_A, p * WGS84_B)  # parametric latitude, first guess
    for _ in range(3):
        sb, cb = np.sin(beta), np.cos(beta)
        lat = np.arctan2(z + WGS84_EP2 * WGS84_B * sb**3, p - WGS84_E2 * WGS84_A * cb**3)
        beta = np.arctan2((1.0 - WGS84_F) * np.sin(lat), np.cos(lat))
    sin_lat, cos_lat = np.sin(lat), np.cos(lat)
    alt = p * cos_lat + z * sin_lat - WGS84_A * np.sqrt(1.0 - WGS84_E2 * sin_lat**2)
    return np.stack([lat, lon, alt], axis=-1)


def ecef_to_enu_matrix(lat: float, lon: float) -> Array:
    """R with p_enu = R (p_ecef - p_ref) at the reference latitude/longitude (rad)."""
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    return np.array(
        [
            [-so, co, 0.0],
            [-sl * co, -sl * so, cl],
            [cl * co, cl * so, sl],
        ]
    )


class EnuFrame:
    """Local tangent plane with its origin at (lat0, lon0, alt0): rad, rad, m."""

    def __init__(self, lat0: float, lon0: float, alt0: float = 0.0) -> None:
        if not (np.isfinite([lat0, lon0, alt0]).all() and abs(lat0) <= np.pi / 2):
            raise ValueError(f"invalid ENU origin lat={lat0} lon={lon0} alt={alt0}")
        self.lat0, self.lon0, self.alt0 = float(lat0), float(lon0), float(alt0)
        self.origin_ecef: Array = lla_to_ecef(lat0, lon0, alt0)
        self.rotation: Array = ecef_to_enu_matrix(lat0, lon0)

    def ecef_to_enu(self, ecef: ArrayLike) -> Array:
        return (np.asarray(ecef, dtype=np.float64) - self.origin_ecef) @ self.rotation.T

    def enu_to_ecef(self, enu: ArrayLike) -> Array:
        return np.asarray(enu, dtype=np.float64) @ self.rotation + self.origin_ecef

    def to_enu(self, lat: ArrayLike, lon: ArrayLike, alt: ArrayLike) -> Array:
        """Geodetic (rad, rad, m) -> ENU (..., 3) in m."""
        return self.ecef_to_enu(lla_to_ecef(lat, lon, alt))

    def to_lla(self, e: ArrayLike, n: ArrayLike, u: ArrayLike) -> Array:
        """ENU (m) -> (..., 3) of latitude, longitude (rad), height (m)."""
        enu = np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (e, n, u))), axis=-1)
        return ecef_to_lla(self.enu_to_ecef(enu))

    def __repr__(self) -> str:
        return f"EnuFrame(lat0={self.lat0!r}, lon0={self.lon0!r}, alt0={self.alt0!r})"
