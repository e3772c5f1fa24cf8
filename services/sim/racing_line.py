"""Driving line: arc-length parametrised path with heading, curvature and a grip-limited speed profile.

Also the small path-geometry toolkit the track builders share (turtle builder, resampling, curvature).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.sim.track import StopZone, Track, TrackError

G = 9.81
LINE_DS = 0.25  # driving line sample spacing [m]
RUN_OUT_M = 15.0  # path kept beyond the stop point so the driver's look-ahead has points


# --------------------------------------------------------------------------------------------- geometry


class PathBuilder:
    """Turtle that lays out straights, arcs and slaloms as densely sampled points."""

    def __init__(self, x: float, y: float, heading: float, ds: float = 0.05) -> None:
        self.x, self.y, self.heading, self.ds = x, y, heading, ds
        self.points: list[tuple[float, float]] = [(x, y)]

    def straight(self, length: float) -> PathBuilder:
        n = max(1, math.ceil(length / self.ds))
        c, s = math.cos(self.heading), math.sin(self.heading)
        x0, y0 = self.x, self.y
        for k in range(1, n + 1):
            d = length * k / n
            self.points.append((x0 + d * c, y0 + d * s))
        self.x, self.y = self.points[-1]
        return self

    def arc(self, radius: float, angle: float) -> PathBuilder:
        """Arc of `radius` turning by `angle` (positive: left / counter-clockwise)."""
        n = max(1, math.ceil(abs(angle) * radius / self.ds))
        side = 1.0 if angle > 0 else -1.0
        cx = self.x - side * radius * math.sin(self.heading)
        cy = self.y + side * radius * math.cos(self.heading)
        phi0 = math.atan2(self.y - cy, self.x - cx)
        for k in range(1, n + 1):
            phi = phi0 + angle * k / n
            self.points.append((cx + radius * math.cos(phi), cy + radius * math.sin(phi)))
        self.x, self.y = self.points[-1]
        self.heading += angle
        return self

    def slalom(self, amplitude: float, spacing: float, n_gates: int) -> PathBuilder:
        """Sine weave about the heading, direction change every `spacing` m, ramped in/out over one gap."""
        length = spacing * n_gates
        n = max(2, math.ceil(length / self.ds))
        c, s = math.cos(self.heading), math.sin(self.heading)
        x0, y0 = self.x, self.y
        for k in range(1, n + 1):
            u = length * k / n
            r = min(1.0, u / spacing, (length - u) / spacing)
            d = amplitude * math.sin(math.pi * u / spacing) * r * r * (3.0 - 2.0 * r)
            self.points.append((x0 + u * c - d * s, y0 + u * s + d * c))
        self.x, self.y = x0 + length * c, y0 + length * s
        self.points[-1] = (self.x, self.y)
        return self

    def array(self) -> np.ndarray:
        return np.asarray(self.points, dtype=float)


def dedupe(xy: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Drop consecutive points closer than `tol`."""
    xy = np.asarray(xy, dtype=float)
    keep = np.ones(len(xy), dtype=bool)
    keep[1:] = np.hypot(*np.diff(xy, axis=0).T) > tol
    return xy[keep]


def resample(xy: np.ndarray, ds: float, closed: bool) -> np.ndarray:
    """Uniform arc-length resampling; closed: spacing adjusted so the loop divides evenly (no repeat)."""
    pts = dedupe(xy)
    if closed:
        if np.hypot(*(pts[-1] - pts[0])) < 1e-6:
            pts = pts[:-1]
        pts = np.vstack([pts, pts[:1]])
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    if total <= 0:
        raise TrackError("degenerate path (zero length)")
    n = max(2, round(total / ds))
    t = np.arange(n) * (total / n) if closed else np.linspace(0.0, total, n + 1)
    return np.column_stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])])


def smooth(xy: np.ndarray, sigma_pts: float, closed: bool) -> np.ndarray:
    """Gaussian smoothing over `sigma_pts` samples (ends pinned for open paths)."""
    if sigma_pts <= 0:
        return xy.copy()
    half = int(3 * sigma_pts) + 1
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_pts) ** 2)
    k /= k.sum()
    if closed:
        padded = np.concatenate([xy[-half:], xy, xy[:half]])
    else:
        padded = np.concatenate([np.repeat(xy[:1], half, 0), xy, np.repeat(xy[-1:], half, 0)])
    out = np.column_stack([np.convolve(padded[:, i], k, mode="valid") for i in range(2)])
    if not closed:
        out[0], out[-1] = xy[0], xy[-1]
    return out


def heading_curvature(xy: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Heading (unwrapped) and signed curvature (positive: left) of a uniformly sampled path."""
    if closed:
        nxt, prv = np.roll(xy, -1, 0), np.roll(xy, 1, 0)
        d1 = (nxt - prv) / 2.0
        d2 = nxt - 2 * xy + prv
    else:
        d1 = np.gradient(xy, axis=0)
        d2 = np.gradient(d1, axis=0)
    heading = np.unwrap(np.arctan2(d1[:, 1], d1[:, 0]))
    norm = np.hypot(d1[:, 0], d1[:, 1])
    curvature = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(norm, 1e-12) ** 3
    return heading, curvature


def path_length(xy: np.ndarray, closed: bool) -> float:
    pts = np.vstack([xy, xy[:1]]) if closed else xy
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


def project(xy: np.ndarray, point: tuple[float, float]) -> int:
    """Index of the path sample nearest to `point`."""
    return int(np.argmin(np.hypot(xy[:, 0] - point[0], xy[:, 1] - point[1])))


# ------------------------------------------------------------------------------------------ speed profile


@dataclass(frozen=True)
class SpeedLimits:
    """Grip limits for the speed profile (friction ellipse between lateral and longitudinal)."""

    a_lat: float = 1.5 * G
    a_accel: float = 8.0
    a_brake: float = 10.0
    v_max: float = 36.0


def speed_profile(
    curvature: np.ndarray, ds: float, limits: SpeedLimits, n_stop: int | None = None
) -> np.ndarray:
    """Forward-backward pass: v = 0 at index 0 and from `n_stop` on (default: the last sample)."""
    kappa = np.abs(np.asarray(curvature, dtype=float)).tolist()
    n = len(kappa)
    stop = n - 1 if n_stop is None else min(max(n_stop, 0), n - 1)
    vlim = [min(limits.v_max, math.sqrt(limits.a_lat / k)) if k > 1e-9 else limits.v_max for k in kappa]

    def avail(a_max: float, v: float, k: float) -> float:
        u = v * v * k / limits.a_lat
        return a_max * math.sqrt(max(0.0, 1.0 - u * u))

    v = [0.0] * n
    for i in range(1, stop + 1):
        vp = v[i - 1]
        v[i] = min(vlim[i], math.sqrt(vp * vp + 2.0 * ds * max(avail(limits.a_accel, vp, kappa[i - 1]), 0.3)))
    v[stop] = 0.0
    for i in range(stop - 1, -1, -1):
        vn = v[i + 1]
        v[i] = min(v[i], math.sqrt(vn * vn + 2.0 * ds * max(avail(limits.a_brake, vn, kappa[i + 1]), 0.3)))
    return np.asarray(v)


# ------------------------------------------------------------------------------------------ driving line


@dataclass
class DrivingLine:
    """The path the driver follows, one sample every `ds` metres, plus lap and stop bookkeeping.

    `lap_s` holds the path positions where laps are completed (timing-line crossings or circle laps);
    the car should come to rest at `s_stop`.
    """

    ds: float
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    lap_s: np.ndarray
    s_stop: float

    @property
    def n(self) -> int:
        return len(self.x)

    @property
    def s(self) -> np.ndarray:
        return np.arange(self.n) * self.ds

    def laps_done(self, s: float) -> int:
        return int(np.searchsorted(self.lap_s, s, side="right"))


def _line_from_points(
    xy: np.ndarray, ds: float, lap_s: list[float], s_stop: float, limits: SpeedLimits, smooth_pts: float = 0.0
) -> DrivingLine:
    xy = resample(xy, ds, closed=False)
    ds_eff = path_length(xy, False) / (len(xy) - 1)
    if smooth_pts:
        xy = smooth(xy, smooth_pts, closed=False)
    heading, curvature = heading_curvature(xy, closed=False)
    n_stop = round(s_stop / ds_eff)
    v = speed_profile(curvature, ds_eff, limits, n_stop)
    vn = np.append(v[1:], 0.0)
    accel = (vn**2 - v**2) / (2 * ds_eff)
    return DrivingLine(ds_eff, xy[:, 0], xy[:, 1], heading, curvature, v, accel, np.asarray(lap_s), s_stop)


def _skidpad_line(track: Track, limits: SpeedLimits, ds: float) -> DrivingLine:
    sp = track.skidpad
    assert sp is not None
    c, s = math.cos(sp.heading), math.sin(sp.heading)
    mx, my = sp.crossing
    sx, sy = track.start_pose[0], track.start_pose[1]
    entry = max(1.0, (mx - sx) * c + (my - sy) * s)
    tx, ty = track.stop_zone.target
    exit_len = (tx - mx) * c + (ty - my) * s
    if exit_len <= sp.outer_radius:
        raise TrackError("skidpad stop zone lies inside the circles")
    circle = 2 * math.pi * sp.radius
    b = PathBuilder(mx - entry * c, my - entry * s, sp.heading)
    b.straight(entry).arc(sp.radius, -4 * math.pi).arc(sp.radius, 4 * math.pi).straight(exit_len + RUN_OUT_M)
    lap_s = [entry + k * circle for k in range(1, 5)]
    return _line_from_points(b.array(), ds, lap_s, entry + 4 * circle + exit_len, limits, smooth_pts=1.0 / ds)


def _closed_line(track: Track, laps: int, limits: SpeedLimits, ds: float) -> DrivingLine:
    loop = resample(track.centreline, ds, closed=True)
    perimeter = path_length(loop, True)
    n = len(loop)
    i_start = project(loop, track.start_pose[:2])
    line = track.timing_lines[0]
    i_line = project(loop, line.centre)
    ds_eff = perimeter / n
    to_line = ((i_line - i_start) % n) * ds_eff
    stop_after = ((project(loop, track.stop_zone.target) - i_line) % n) * ds_eff
    total = to_line + laps * perimeter + stop_after + RUN_OUT_M
    reps = math.ceil(total / perimeter) + 1
    tiled = np.vstack([np.roll(loop, -i_start, axis=0)] * reps)
    heading, curvature = heading_curvature(np.roll(loop, -i_start, axis=0), closed=True)
    m = round(total / ds_eff) + 1
    curvature = np.tile(curvature, reps)[:m]
    turn = 2 * math.pi * round((heading[-1] - heading[0]) / (2 * math.pi))
    heading = (np.tile(heading, reps) + np.repeat(np.arange(reps), n) * turn)[:m]
    xy = tiled[:m]
    s_stop = to_line + laps * perimeter + stop_after
    v = speed_profile(curvature, ds_eff, limits, round(s_stop / ds_eff))
    vn = np.append(v[1:], 0.0)
    lap_s = [to_line + k * perimeter for k in range(1, laps + 1)]
    return DrivingLine(
        ds_eff,
        xy[:, 0],
        xy[:, 1],
        heading,
        curvature,
        v,
        (vn**2 - v**2) / (2 * ds_eff),
        np.asarray(lap_s),
        s_stop,
    )


def _open_line(track: Track, limits: SpeedLimits, ds: float) -> DrivingLine:
    path = resample(track.centreline, ds, closed=False)
    i0 = project(path, track.start_pose[:2])
    path = path[i0:]
    finish = track.timing_lines[-1]
    ds_eff = path_length(path, False) / max(1, len(path) - 1)
    s_finish = project(path, finish.centre) * ds_eff
    s_stop = project(path, track.stop_zone.target) * ds_eff
    if s_stop <= s_finish:
        raise TrackError("stop zone target lies before the finish line")
    if track.discipline == "acceleration":
        # full throttle to the finish, then brake: stop where the braking from the finish speed ends
        v_finish = min(limits.v_max, math.sqrt(2 * limits.a_accel * s_finish))
        s_stop = min(s_stop, s_finish + v_finish**2 / (2 * limits.a_brake) + 5.0)
    end = path[-1]
    hd = math.atan2(*(path[-1] - path[-2])[::-1])
    extra = s_stop + RUN_OUT_M - (len(path) - 1) * ds_eff
    if extra > 0:
        path = np.vstack([path, PathBuilder(end[0], end[1], hd, ds).straight(extra).array()[1:]])
    return _line_from_points(path, ds, [s_finish], s_stop, limits)


def build_driving_line(
    track: Track, laps: int | None = None, limits: SpeedLimits | None = None, ds: float = LINE_DS
) -> DrivingLine:
    """Driving line for the track's discipline: skidpad figure eight, N closed laps, or an open run."""
    limits = limits or SpeedLimits()
    laps = track.laps if laps is None else laps
    if laps < 1:
        raise TrackError(f"laps must be >= 1, got {laps}")
    if track.discipline == "skidpad":
        if track.skidpad is None:
            raise TrackError("skidpad track without skidpad layout")
        return _skidpad_line(track, limits, ds)
    if track.closed:
        return _closed_line(track, laps, limits, ds)
    return _open_line(track, limits, ds)


def stop_corridor_after(
    loop: np.ndarray, point: tuple[float, float], length: float, width: float
) -> StopZone:
    """Stop zone following a closed centreline for `length` metres after the sample nearest `point`."""
    pts = resample(loop, LINE_DS, closed=True)
    i = project(pts, point)
    n_after = round(length / (path_length(pts, True) / len(pts)))
    idx = (i + np.arange(n_after + 1)) % len(pts)
    return StopZone.corridor(pts[idx], width)
