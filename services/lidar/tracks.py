"""Cone tracks over scans: a cone 10-20 m away spans one or two rings, so one scan's intensity pattern is weak
colour evidence; the same cone seen over several scans (each at other heights on its body, as the car moves)
is strong evidence.

Each scan's cones are moved into the odom frame with the pose at the scan's stamp (cones stand still there) and
matched one-to-one to the live tracks, nearest pairs first, within `gate_m`; an unmatched cone starts a track.
A track sums its cones' tempered class log-likelihoods (`colour.class_scores`) and point counts; the sum is
tempered again to at most `max_evidence` effective points (one cone's returns in neighbouring scans are not
independent). The published colour and confidence of a cone are its track's. A track not matched for
`max_missed` scans ends. Positions stay those of the scan: only the colour evidence is carried.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from services.lidar.settings import TrackParams


def match(a: np.ndarray, b: np.ndarray, gate_m: float) -> list[tuple[int, int, float]]:
    """Greedy one-to-one matching of points a (N, 2) to b (M, 2), nearest pairs first: (i, j, distance)."""
    if len(a) == 0 or len(b) == 0:
        return []
    pairs = cKDTree(a).sparse_distance_matrix(cKDTree(b), gate_m, output_type="ndarray")
    order = np.lexsort((pairs["j"], pairs["i"], pairs["v"]))
    used_a, used_b, out = set(), set(), []
    for i, j, v in pairs[order].tolist():
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            out.append((i, j, v))
    return out


class ConeTracks:
    """The live tracks: position (odom), summed scores, points and effective points, scans since last seen."""

    def __init__(self, params: TrackParams, n_classes: int, effective_points: float) -> None:
        self.params = params
        self.per_scan = effective_points
        self.xy = np.zeros((0, 2))
        self.scores = np.zeros((0, n_classes))
        self.n = np.zeros(0)
        self.eff = np.zeros(0)
        self.missed = np.zeros(0, np.intp)
        self.ids = np.zeros(0, np.int64)
        self.started = 0  # tracks ever started (the next id)

    def __len__(self) -> int:
        return len(self.xy)

    def update(self, xy: np.ndarray, scores: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                  np.ndarray]:
        """One scan's cones (odom xy (K, 2), scores (K, C), points (K,)) -> per cone its track's tempered
        summed scores (K, C), summed points (K,) and track id (K,)."""
        k = len(xy)
        slot = np.full(k, -1, np.intp)
        for i, j, _ in match(xy, self.xy, self.params.gate_m):
            slot[i] = j
        self.missed += 1
        new = np.flatnonzero(slot < 0)
        slot[new] = len(self.xy) + np.arange(len(new))
        self._grow(len(new))
        self.xy[slot] = xy
        self.scores[slot] += scores
        self.n[slot] += n
        self.eff[slot] += np.minimum(n, self.per_scan)
        self.missed[slot] = 0
        temper = np.minimum(1.0, self.params.max_evidence / np.maximum(self.eff[slot], 1.0))
        out = self.scores[slot] * temper[:, None], self.n[slot].copy(), self.ids[slot].copy()
        self._prune()
        return out

    def _grow(self, m: int) -> None:
        c = self.scores.shape[1]
        self.xy = np.vstack([self.xy, np.zeros((m, 2))])
        self.scores = np.vstack([self.scores, np.zeros((m, c))])
        self.n = np.concatenate([self.n, np.zeros(m)])
        self.eff = np.concatenate([self.eff, np.zeros(m)])
        self.missed = np.concatenate([self.missed, np.zeros(m, np.intp)])
        self.ids = np.concatenate([self.ids, self.started + np.arange(m)])
        self.started += m

    def _prune(self) -> None:
        live = self.missed < self.params.max_missed
        if not live.all():
            self.xy, self.scores, self.n = self.xy[live], self.scores[live], self.n[live]
            self.eff, self.missed, self.ids = self.eff[live], self.missed[live], self.ids[live]
