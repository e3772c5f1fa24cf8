"""The track ahead from coloured cones: each boundary as an ordered chain, then the midline between them.

FS rules: blue cones on the left, yellow on the right, lanes 3 m wide at the least (D 8.4; `protocols.md`).
A boundary is grown greedily from the car: the next cone is the nearest one ahead within `max_step` whose
direction turns by at most `max_turn` from the chain's (a false cone off the track, or one of the other side,
breaks neither rule often enough to be taken); orange cones (timing lines, lanes) join whichever boundary they
continue without crossing the lane. The midline pairs each cone with the other boundary's polyline
(the nearest point on it) when the gap is a lane width; where one colour is missing (not yet seen, or gone) the
seen boundary is offset inwards by half the nominal lane width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.enums import ConeColour


@dataclass(frozen=True, slots=True)
class BoundaryParams:
    max_step: float = 8.5  # [m] between neighbouring cones of one boundary (rules: <= 5 m; one missed: ~8 m)
    max_turn: float = math.radians(60.0)  # chain direction change per cone
    lane_min: float = 2.5  # [m] a left-right pair narrower than this is no lane
    lane_max: float = 7.0
    half_lane: float = 1.75  # [m] offset of a boundary seen alone
    min_spacing: float = 0.5  # [m] midline points closer than this are merged
    max_cones: int = 24  # per boundary chain: ~100 m of track ahead, more than the speed profile needs to stop
    # from v_max; a whole frozen map (trackdrive: ~300 cones) chained every cycle cost 20-40 ms


def order_chain(xy: np.ndarray, start: np.ndarray, heading: float, p: BoundaryParams,
                either: np.ndarray | None = None, side: float = 0.0) -> np.ndarray:
    """The points of `xy` in driving order from `start` along `heading`: the greedy chain of the module doc.
    `either`: cones that may belong to this boundary (orange ones: timing lines, lanes) when they lie on its
    `side` of the chain's direction (+1 left, -1 right) or ahead of it, not across the lane.

    Each step takes the nearest free point within `max_step` that passes the turn and side rules: the points'
    distances to each other are one matrix, computed once, and a step reads its point's row nearest first until
    a candidate passes, instead of measuring every point (a plan chains ~100-300 map cones every 100 ms)."""
    own = np.asarray(xy, float).reshape(-1, 2)
    extra = np.zeros((0, 2)) if either is None else np.asarray(either, float).reshape(-1, 2)
    pts = np.vstack([own, extra])
    n = len(pts)
    if n == 0:
        return np.zeros((0, 2))
    n_own = len(own)
    px, py = pts[:, 0].tolist(), pts[:, 1].tolist()
    start = np.asarray(start, float)
    dist = np.hypot(pts[:, None, 0] - pts[None, :, 0], pts[:, None, 1] - pts[None, :, 1])
    from_start = np.hypot(pts[:, 0] - start[0], pts[:, 1] - start[1])
    cos_max = math.cos(p.max_turn)
    free = [True] * n
    out: list[int] = []
    x, y = float(start[0]), float(start[1])
    ux, uy = math.cos(heading), math.sin(heading)
    row = from_start
    while len(out) < p.max_cones:
        order = np.argsort(row, kind="stable")
        step = None
        for j in order[: int(np.count_nonzero(row <= p.max_step))].tolist():
            if not free[j]:
                continue
            dx, dy = px[j] - x, py[j] - y
            d = math.hypot(dx, dy)
            if d <= 1e-6 or (dx * ux + dy * uy) / d < cos_max:
                continue
            if j >= n_own and side * (ux * dy - uy * dx) < -0.5:
                continue
            step = (j, dx / d, dy / d)
            break
        if step is None:
            break
        chosen = step[0]
        free[chosen] = False
        out.append(chosen)
        if len(out) > 1:  # cone to cone (the car to the first cone is no direction of the boundary)
            ux, uy = step[1], step[2]
        x, y = px[chosen], py[chosen]
        row = dist[chosen]
    return pts[out] if out else np.zeros((0, 2))


def _nearest_on_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """For each of `points` (M, 2), the nearest point on the polyline `poly` (K, 2)."""
    if len(poly) == 1:
        return np.repeat(poly[:1], len(points), axis=0)
    a, ab = poly[:-1], np.diff(poly, axis=0)  # (K-1, 2)
    ap = points[:, None, :] - a[None, :, :]  # (M, K-1, 2)
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    q = a[None] + t[..., None] * ab[None]
    best = np.argmin(np.hypot(*(q - points[:, None, :]).transpose(2, 0, 1)), axis=1)
    return q[np.arange(len(points)), best]


def _offset(chain: np.ndarray, side: float, half: float, start: np.ndarray, heading: float) -> np.ndarray:
    """A boundary moved by `half` to its inner side (side = -1: a left boundary, moved right)."""
    pts = np.vstack([start, chain])
    tangent = np.gradient(pts, axis=0)[1:]
    if len(chain) == 1:
        tangent = np.array([[math.cos(heading), math.sin(heading)]])
    tangent /= np.maximum(np.hypot(tangent[:, 0], tangent[:, 1]), 1e-9)[:, None]
    normal_left = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return chain + side * half * normal_left


def midline(xy: np.ndarray, colour: np.ndarray, start: np.ndarray, heading: float,
            p: BoundaryParams | None = None) -> np.ndarray:
    """(N, 2) midline points in driving order, from the car at `start` / `heading` (empty: nothing to go on)."""
    p = p or BoundaryParams()
    xy = np.asarray(xy, float).reshape(-1, 2)
    colour = np.asarray(colour).reshape(-1)
    blue, yellow = xy[colour == ConeColour.BLUE], xy[colour == ConeColour.YELLOW]
    orange = xy[(colour == ConeColour.ORANGE) | (colour == ConeColour.BIG_ORANGE)]
    left = order_chain(blue, start, heading, p, orange, +1.0) if len(blue) else np.zeros((0, 2))
    right = order_chain(yellow, start, heading, p, orange, -1.0) if len(yellow) else np.zeros((0, 2))
    mids: list[np.ndarray] = []
    for chain, other, inward in ((left, right, -1.0), (right, left, 1.0)):
        if not len(chain):
            continue
        alone = _offset(chain, inward, p.half_lane, start, heading)
        nearest = _nearest_on_polyline(chain, other) if len(other) else None
        for i, (c, c_alone) in enumerate(zip(chain, alone, strict=True)):
            if nearest is None:
                mids.append(c_alone)
                continue
            q = nearest[i]
            gap = float(np.hypot(*(c - q)))
            if p.lane_min <= gap <= p.lane_max:
                mids.append((c + q) / 2)
            elif gap > p.lane_max:  # the other side not seen (yet) here
                mids.append(c_alone)
    if not mids:
        return np.zeros((0, 2))
    pts = np.asarray(mids)
    # the midpoints in driving order: the same chain rule, a lane's midpoints being closer than its cones
    pts = order_chain(pts, start, heading, BoundaryParams(max_step=p.max_step * 1.5, max_turn=p.max_turn,
                                                          max_cones=2 * p.max_cones))
    keep = [0]
    for i in range(1, len(pts)):
        if np.hypot(*(pts[i] - pts[keep[-1]])) >= p.min_spacing:
            keep.append(i)
    return pts[keep]


def resample(path: np.ndarray, ds: float = 1.0) -> np.ndarray:
    """The path at even arc-length steps of `ds` (linear between its points; the end point kept): the speed
    profile reads curvature over a fixed length, not over however the cone pairs happened to fall."""
    pts = np.asarray(path, float)
    if len(pts) < 2:
        return pts
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    keep = np.concatenate([[True], np.diff(s) > 1e-9])
    pts, s = pts[keep], s[keep]
    at = np.append(np.arange(0.0, s[-1], ds), s[-1])
    return np.stack([np.interp(at, s, pts[:, 0]), np.interp(at, s, pts[:, 1])], axis=1)
