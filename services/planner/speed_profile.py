"""A speed profile along a path from the car's g-g limits: the curvature caps the speed (a_lat = v^2 k), then a
forward pass limits acceleration and a backward pass braking, each using the part of the friction ellipse the
corner leaves (combined slip). An open path (the track seen so far) ends at standstill: the car can always stop
within what it has seen. A closed one (a lap of the frozen map) is periodic: the passes run around twice."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class SpeedLimits:
    a_lat: float = 15.0  # [m/s^2] usable lateral acceleration (the car's; config [services.planner] to come)
    a_accel: float = 8.0  # [m/s^2] drive
    a_brake: float = 12.0  # [m/s^2] braking
    v_max: float = 20.0  # [m/s]


# the curvature's chord for the speed cap, in path points (the planner's paths are resampled at 1 m): over +-2 m
# the midline's jitter from cone pairs read as curvature and capped the speed (peak lateral acceleration 11.9
# m/s^2 against the product's a_lat of 15); over +-4 m the car reaches ~14.8
CURVATURE_STRIDE = 4


def curvature(xy: np.ndarray, closed: bool, stride: int = CURVATURE_STRIDE) -> np.ndarray:
    """Signed curvature at each point (Menger: the points `stride` before and after); 0 at an open path's ends."""
    n = len(xy)
    k = np.zeros(n)
    if n < 3:
        return k
    stride = max(1, min(stride, (n - 1) // 2))
    idx = np.arange(n)
    if closed:
        a, b, c = (xy[np.mod(idx + o, n)] for o in (-stride, 0, stride))
    else:
        a, b, c = xy[np.clip(idx - stride, 0, n - 1)], xy, xy[np.clip(idx + stride, 0, n - 1)]
    ab, bc, ca = b - a, c - b, a - c
    cross = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]
    den = np.hypot(*ab.T) * np.hypot(*bc.T) * np.hypot(*ca.T)
    k = np.divide(2.0 * cross, den, out=np.zeros(n), where=den > 1e-12)
    if not closed:
        k[0] = k[-1] = 0.0
    return k


def _pass(v: np.ndarray, ds: np.ndarray, a_max: float, a_lat_used: np.ndarray, a_lat: float) -> np.ndarray:
    out = v.copy()
    for i in range(1, len(v)):
        room = max(0.0, 1.0 - (a_lat_used[i - 1] / a_lat) ** 2)
        out[i] = min(out[i], math.sqrt(out[i - 1] ** 2 + 2.0 * a_max * math.sqrt(room) * ds[i - 1]))
    return out


def speed_profile(xy: np.ndarray, closed: bool, limits: SpeedLimits, v_start: float = 0.0) -> np.ndarray:
    """Speed [m/s] at each point of `xy` (N, 2); open paths start at `v_start` and end at 0."""
    n = len(xy)
    if n == 0:
        return np.zeros(0)
    k = np.abs(curvature(xy, closed))
    v = np.minimum(limits.v_max, np.sqrt(limits.a_lat / np.maximum(k, 1e-9)))
    seg = np.diff(xy, axis=0, append=xy[:1] if closed else xy[-1:])
    ds = np.hypot(*seg.T)
    if closed:
        v2, ds2, k2 = np.tile(v, 2), np.tile(ds, 2), np.tile(k, 2)
        fwd = _pass(v2, ds2, limits.a_accel, k2 * v2**2, limits.a_lat)
        back = _pass(fwd[::-1], np.roll(ds2[::-1], -1), limits.a_brake, (k2 * fwd**2)[::-1], limits.a_lat)[::-1]
        return np.minimum(back[:n], back[n:])
    v[0] = min(v[0], max(v_start, 0.0))
    v[-1] = 0.0
    fwd = _pass(v, ds, limits.a_accel, k * v**2, limits.a_lat)
    back = _pass(fwd[::-1], ds[:-1][::-1] if n > 1 else ds, limits.a_brake, (k * fwd**2)[::-1], limits.a_lat)
    return back[::-1]
