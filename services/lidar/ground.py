"""Ground removal on a polar grid around the sensor: radial sectors x range bins.

Per bin: the lowest point, then the bin's level = mean z of the points within `band_m` of that lowest point
(the minimum alone is biased low by the range noise). Levels are then checked outward along each sector,
starting from the configured ground plane z at the sensor: a bin is accepted if its level rises at most
`max_step_m` + `max_slope` x (the empty distance since the last accepted bin of the sector; at most
`max_rise_m`) above that bin's level (the first
bin of a sector gets `first_step_m`, for the body's pitch and roll). A bin that rises more is filled by an
object, not ground (a cone with no ground return beside it, typical beyond the range at which asphalt
returns), and like an empty bin it takes the last accepted level. Ground = points below level + `offset_m`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GroundParams:
    sectors: int = 180
    bin_m: float = 1.0
    max_range_m: float = 40.0
    band_m: float = 0.08
    offset_m: float = 0.04
    max_step_m: float = 0.04
    max_slope: float = 0.03
    first_step_m: float = 0.15
    max_rise_m: float = 0.07  # cap of the allowance across empty bins (a cone's lowest ring sits ~0.1 m up)

    def __post_init__(self) -> None:
        if not (self.sectors >= 4 and self.bin_m > 0 and self.max_range_m > self.bin_m and self.band_m > 0
                and self.offset_m > 0 and self.max_step_m > 0):
            raise ValueError(f"bad ground parameters {self}")

    @property
    def bins(self) -> int:
        return int(np.ceil(self.max_range_m / self.bin_m))


@dataclass(frozen=True)
class GroundGrid:
    """The level of each bin, (sectors * bins,), and how to find a point's bin."""

    params: GroundParams
    level: np.ndarray
    sensor_xy: np.ndarray

    def bin_of(self, xy: np.ndarray) -> np.ndarray:
        rel = xy - self.sensor_xy
        az = np.arctan2(rel[:, 1], rel[:, 0])
        return bin_index(self.params, az, np.hypot(rel[:, 0], rel[:, 1]))

    def level_at(self, xy: np.ndarray) -> np.ndarray:
        return self.level[self.bin_of(xy)]


def bin_index(p: GroundParams, azimuth: np.ndarray, rho: np.ndarray) -> np.ndarray:
    sector = ((azimuth + np.pi) * (p.sectors / (2 * np.pi))).astype(np.intp) % p.sectors
    rbin = np.minimum((rho / p.bin_m).astype(np.intp), p.bins - 1)
    return sector * p.bins + rbin


def segment_ground(p: GroundParams, z: np.ndarray, bins: np.ndarray, plane_z: float,
                   sensor_xy: np.ndarray) -> tuple[np.ndarray, GroundGrid]:
    """Points' z and bin index (from `bin_index`) -> (ground mask, grid of levels)."""
    nb = p.sectors * p.bins
    zmin = np.full(nb, np.inf, dtype=z.dtype)  # the dtype of z: ufunc.at's fast path (~30x) needs no casting
    np.minimum.at(zmin, bins, z)
    near = z < zmin[bins] + p.band_m
    cnt = np.bincount(bins[near], minlength=nb)
    s = np.bincount(bins[near], weights=z[near], minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        level = (s / cnt).reshape(p.sectors, p.bins)
    seen = cnt.reshape(p.sectors, p.bins) > 0
    level = _walk_out(p, level, seen, plane_z).ravel()
    return z < level[bins] + p.offset_m, GroundGrid(p, level, np.asarray(sensor_xy, float))



def _walk_out(p: GroundParams, level: np.ndarray, seen: np.ndarray, plane_z: float) -> np.ndarray:
    out = np.empty_like(level)
    ref = np.full(p.sectors, plane_z)
    last = np.full(p.sectors, -1)
    for i in range(p.bins):
        allow = np.where(last < 0, p.first_step_m,
                         np.minimum(p.max_step_m + p.max_slope * p.bin_m * (i - last), p.max_rise_m))
        ok = seen[:, i] & (level[:, i] <= ref + allow)
        ref = np.where(ok, level[:, i], ref)
        last = np.where(ok, i, last)
        out[:, i] = ref
    return out
