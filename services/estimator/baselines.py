"""What the estimator is compared with, each as a Track (stamps + whatever states it has, in enu / body):

- gnss_raw: each antenna fix moved to the body origin with the measured dual-antenna heading and its lever
  arm (p = z - R(theta)^T p_s, theta = heading - theta_s), both antennas averaged when they share a stamp;
  heading from the dual-antenna heading; no velocity or yaw rate.
- ins_solution: the VN-300's own INS (enu relative to p_ref; VectorNav yaw from north clockwise ->
  theta = pi/2 - yaw; NED velocity turned into body with that heading); no yaw rate.
- smoother: the offline RTS smoother over the very events the causal filter fused, the bound a causal filter
  with the same models can approach.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from schemas.messages import GnssFix, Heading, InsSolution
from services.common.angles import wrap
from services.estimator.fusion import FusionConfig
from services.estimator.settings import Geometry
from services.estimator.smoother import rts_smooth


@dataclass
class Track:
    """A trajectory to score: stamps (ns) and states by name (x, y, theta, vx, vy, r); P (N, 6, 6) if any."""

    stamps: np.ndarray
    states: dict[str, np.ndarray] = field(default_factory=dict)
    P: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.stamps)


def gnss_raw(fixes: Iterable[GnssFix], headings: Iterable[Heading], geometry: Geometry,
             max_heading_age_ns: int = 50_000_000) -> Track:
    hs = sorted((h.header.stamp, h.heading) for h in headings)
    h_t = np.array([s for s, _ in hs], dtype=np.int64)
    h_v = np.array([v for _, v in hs], dtype=float)
    by_stamp: dict[int, list[np.ndarray]] = {}
    theta_at: dict[int, float] = {}
    for f in fixes:
        if f.antenna not in (1, 2) or not np.all(np.isfinite(f.enu[:2])) or not len(h_t):
            continue
        t = f.header.stamp
        i = int(np.searchsorted(h_t, t, side="right")) - 1
        if i < 0 or t - h_t[i] > max_heading_age_ns:
            continue
        th = float(wrap(np.array(h_v[i] - geometry.heading_angle)))
        sx, sy = geometry.gnss[f.antenna - 1]
        c, s = math.cos(th), math.sin(th)
        by_stamp.setdefault(t, []).append(f.enu[:2] - np.array([c * sx - s * sy, s * sx + c * sy]))
        theta_at[t] = th
    stamps = np.array(sorted(by_stamp), dtype=np.int64)
    xy = np.array([np.mean(by_stamp[t], axis=0) for t in stamps]).reshape(-1, 2)
    return Track(stamps, {"x": xy[:, 0], "y": xy[:, 1], "theta": np.array([theta_at[t] for t in stamps])})


def ins_solution(solutions: Iterable[InsSolution]) -> Track:
    rows = sorted((m.header.stamp, m) for m in solutions if np.all(np.isfinite(m.enu[:2])))
    stamps = np.array([s for s, _ in rows], dtype=np.int64)
    if not rows:
        return Track(stamps)
    enu = np.array([m.enu[:2] for _, m in rows])
    theta = wrap(math.pi / 2 - np.array([m.ypr[0] for _, m in rows]))
    vn = np.array([m.vel_ned[0] for _, m in rows])
    ve = np.array([m.vel_ned[1] for _, m in rows])
    c, s = np.cos(theta), np.sin(theta)
    return Track(stamps, {"x": enu[:, 0], "y": enu[:, 1], "theta": theta,
                          "vx": c * ve + s * vn, "vy": -s * ve + c * vn})


def smoother(events: list[tuple], config: FusionConfig, every: int = 1) -> Track:
    """RTS over the events (as EstimatorCore.event_log gives them); every n-th smoothed event is kept."""
    sm = rts_smooth(events, config)
    sel = slice(None, None, max(1, every))
    x = sm.x[sel]
    return Track(sm.stamps[sel], {"x": x[:, 0], "y": x[:, 1], "theta": x[:, 2], "vx": x[:, 3], "vy": x[:, 4],
                                  "r": x[:, 5]}, sm.P[sel][:, :6, :6])
