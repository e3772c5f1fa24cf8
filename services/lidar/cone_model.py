"""Cone geometry (FS rules) and the model check of a cluster: footprint, height, point count for its range.

A cone's body is modelled as a circular frustum standing on the ground (the square base plate is ignored):
small 0.228 x 0.228 x 0.325 m, big 0.285 x 0.285 x 0.505 m. The expected number of returns at distance d is
the frustum's silhouette area over the footprint of one pixel, (d * dAz) * (d * dEl), with dAz = 2 pi / W and
dEl the mean beam spacing. The position estimate moves each point away from the sensor by pi/4 * r(h) (the mean
depth of a circle's visible half-surface sampled evenly across its width, at that point's radius r(h)) before
averaging, which puts the centroid on the cone axis instead of on its near surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ConeSize:
    base_radius: float
    top_radius: float
    height: float

    @property
    def silhouette_m2(self) -> float:
        return (self.base_radius + self.top_radius) * self.height


SMALL = ConeSize(0.11, 0.02, 0.325)
BIG = ConeSize(0.14, 0.025, 0.505)


@dataclass(frozen=True)
class ConeCheck:
    """Limits of the cone model check. Heights are above the local ground estimate."""

    max_radius_m: float = 0.30  # farthest point from the cluster centroid (xy)
    # the highest point must clear ground noise; 15-20 m away often only the wide base is hit (the upper body
    # is narrower than a column's spacing), so this sits just above the ground band (was 0.08: recall 0.90 there)
    min_top_m: float = 0.05
    max_top_m: float = 0.65
    max_bottom_m: float = 0.35  # a cone stands on the ground
    min_points: int = 1
    min_fraction: float = 0.15  # of the expected count for a small cone (partly hidden cones; was 0.25)
    max_fraction: float = 4.0  # of the expected count for a big cone (plus `max_extra`)
    max_extra: int = 12

    def __post_init__(self) -> None:
        if not (self.max_radius_m > 0 and 0 <= self.min_top_m < self.max_top_m and self.min_points >= 1
                and 0 <= self.min_fraction <= self.max_fraction):
            raise ValueError(f"bad cone check limits {self}")


def expected_points(distance: np.ndarray, size: ConeSize, d_az: float, d_el: float) -> np.ndarray:
    d = np.maximum(np.asarray(distance, dtype=float), 0.5)
    return size.silhouette_m2 / ((d * d_az) * (d * d_el))


def check_clusters(check: ConeCheck, n: np.ndarray, distance: np.ndarray, radius: np.ndarray, top: np.ndarray,
                   bottom: np.ndarray, d_az: float, d_el: float) -> np.ndarray:
    """Boolean (K,) mask of the clusters that pass the model check (all inputs (K,))."""
    n_small = expected_points(distance, SMALL, d_az, d_el)
    n_big = expected_points(distance, BIG, d_az, d_el)
    return ((radius <= check.max_radius_m) & (top >= check.min_top_m) & (top <= check.max_top_m)
            & (bottom <= check.max_bottom_m) & (n >= check.min_points) & (n >= check.min_fraction * n_small)
            & (n <= check.max_fraction * n_big + check.max_extra))


def axis_offsets(height: np.ndarray, big: np.ndarray) -> np.ndarray:
    """Per point: how far (m) the cone axis lies behind the point along the sensor's ray, pi/4 * r(h)."""
    h = np.asarray(height, dtype=float)
    r0 = np.where(big, BIG.base_radius, SMALL.base_radius)
    r1 = np.where(big, BIG.top_radius, SMALL.top_radius)
    hh = np.where(big, BIG.height, SMALL.height)
    return np.pi / 4 * (r0 - (r0 - r1) * np.clip(h / hh, 0.0, 1.0))


@dataclass(frozen=True)
class PositionNoise:
    """Position covariance model (1 sigma): range noise per point, model error, bearing quantisation."""

    range_std_m: float = 0.015
    model_std_m: float = 0.03  # the axis correction's error (shape, partial views)
    bearing_std_rad: float = 0.002  # mounting / timing residual


def position_covariance(xy: np.ndarray, sensor_xy: np.ndarray, n: np.ndarray, n_cols: np.ndarray, d_az: float,
                        noise: PositionNoise) -> np.ndarray:
    """(K, 2, 2) covariance in body: radial var = sr^2 / n + model^2, tangential var = (d dAz)^2 / (12 ncols)
    + model^2 + (d sb)^2, rotated by the bearing."""
    rel = xy - sensor_xy
    d = np.hypot(rel[:, 0], rel[:, 1])
    b = np.arctan2(rel[:, 1], rel[:, 0])
    var_r = noise.range_std_m ** 2 / np.maximum(n, 1) + noise.model_std_m ** 2
    var_t = ((d * d_az) ** 2 / (12 * np.maximum(n_cols, 1)) + noise.model_std_m ** 2
             + (d * noise.bearing_std_rad) ** 2)
    c, s = np.cos(b), np.sin(b)
    cov = np.empty((len(xy), 2, 2))
    cov[:, 0, 0] = c * c * var_r + s * s * var_t
    cov[:, 1, 1] = s * s * var_r + c * c * var_t
    cov[:, 0, 1] = cov[:, 1, 0] = c * s * (var_r - var_t)
    return cov
