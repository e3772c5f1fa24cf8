"""Mapping phase: keyframes, association, tentative landmarks, colour votes and loop closure on one graph.

Per scan: predict the keyframe pose from the last solved pose and the relative motion; when back at the start
after a loop, register the scan onto the old part of the map (map matching, which tolerates drift larger than
the gate); assign detections one-to-one to confirmed landmarks (gated Mahalanobis, Hungarian); try the rest
against tentative landmarks, which enter the graph (with all their sightings) once seen `confirm_sightings`
times; update iSAM2.

A Mapper can be seeded (`seed`, before `start`) with the landmarks of a map a previous SLAM process published
(services/slam/core.py, restart): each enters the graph with its position and covariance as a prior, its colour
(as that many votes as it had sightings), its sightings and its id, so association carries on against them and
new landmarks get ids after the map's largest. The first scan is registered onto them (map matching, with the
Localiser's start rule), and until one registers every keyframe's scan is tried (as at a loop closure, the
corrected pose the keyframe's initial value): a restart whose first scans see too little of the kept map, or
start too far off it for the gate, joins it when it comes back to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from schemas.enums import ConeColour
from schemas.messages import ConeMap
from services.slam.association import (
    associate,
    mahalanobis2,
    match_to_map,
    predicted_measurements,
    start_min_inliers,
)
from services.slam.config import SlamConfig
from services.slam.geometry import compose, rot, to_world
from services.slam.graph import SlamGraph, bearing_range

N_COLOURS = len(ConeColour)
NOT_SEEN = 2**62  # Landmarks.last_k of a seeded landmark this process has not seen yet


@dataclass(slots=True)
class Scan:
    """A validated detection set: body frame at `stamp`."""

    stamp: int
    xy: np.ndarray
    cov: np.ndarray
    colour: np.ndarray
    confidence: np.ndarray

    def __len__(self) -> int:
        return len(self.xy)


def colour_vote(votes: np.ndarray, colour: int, confidence: float) -> None:
    """Add one sighting's colour to a vote vector; UNKNOWN does not vote."""
    if 0 < colour < N_COLOURS:
        votes[colour] += max(float(confidence), 1e-3)


def voted_colour(votes: np.ndarray) -> int:
    return int(np.argmax(votes)) if votes.max() > 0 else int(ConeColour.UNKNOWN)


@dataclass(slots=True)
class Tentative:
    xy: np.ndarray  # world, mean of the sightings
    cov: np.ndarray
    sightings: list[tuple[int, float, float, np.ndarray]]  # (keyframe, bearing, range, cov)
    votes: np.ndarray
    last_k: int


@dataclass(slots=True)
class Landmarks:
    """Confirmed landmarks (index j = graph key L(j); `ids` the published ids, j itself unless seeded)."""

    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    votes: list[np.ndarray] = field(default_factory=list)
    sightings: list[int] = field(default_factory=list)
    last_k: list[int] = field(default_factory=list)
    ids: list[int] = field(default_factory=list)

    def add(self, xy: np.ndarray, cov: np.ndarray, votes: np.ndarray, n: int, k: int, ident: int) -> None:
        self.xy = np.vstack([self.xy, xy[None]])
        self.cov = np.concatenate([self.cov, cov[None]])
        self.votes.append(votes)
        self.sightings.append(n)
        self.last_k.append(k)
        self.ids.append(ident)

    def colours(self) -> np.ndarray:
        return np.array([voted_colour(v) for v in self.votes], dtype=np.uint8)


class Mapper:
    def __init__(self, cfg: SlamConfig) -> None:
        self.cfg = cfg
        self.graph = SlamGraph(cfg.huber_k, cfg.relinearize_threshold, cfg.relinearize_skip)
        self.lm = Landmarks()
        self.tentatives: list[Tentative] = []
        self.next_id = 0  # the id of the next confirmed landmark
        self.seeded = 0  # landmarks 0 .. seeded-1 came from a kept map (seed)
        self.registering = False  # seeded, and no scan registered onto those landmarks yet
        self.k = -1
        self.pose = np.zeros(3)
        self.cov = np.eye(3)
        self.first_pose = np.zeros(3)
        self.travelled_m = 0.0
        self.loops = 0
        self.loop_travel_m = 0.0  # travelled at the last closure
        self._armed = False  # far enough from the start (and driven enough) that a return closes a loop
        self._closed_pass = False  # this return to the start has closed its loop
        self.events: dict[str, int] = {"map_matches": 0, "implicit_closures": 0, "promoted": 0, "pruned": 0,
                                   "merged": 0, "registered": 0}

    @property
    def ready_to_freeze(self) -> bool:
        c = self.cfg
        return (c.freeze_after_laps > 0 and self.loops >= c.freeze_after_laps
                and self.travelled_m - self.loop_travel_m >= c.freeze_margin_m)

    def seed(self, cone_map: ConeMap) -> None:
        """Start from a previous process's map (module doc); before `start`. Its landmarks are "old" for the loop
        closure only once this process has seen them: the loop that ends mapping is the one back to where this
        process started, which covers what the outage before it missed."""
        floor = self.cfg.first_pose_floor_m**2 * np.eye(2)
        for ident, xy, cov, colour, n in zip(cone_map.ids, cone_map.xy, cone_map.cov, cone_map.colour,
                                             cone_map.sightings, strict=True):
            votes = np.zeros(N_COLOURS)
            colour_vote(votes, int(colour), float(max(int(n), 1)))
            c = 0.5 * (cov + cov.T)
            self.graph.add_landmark(xy, c + floor)
            self.lm.add(np.asarray(xy, float), c, votes, int(n), NOT_SEEN, int(ident))
        self.next_id = max(self.next_id, int(cone_map.ids.max()) + 1 if len(cone_map.ids) else 0)
        self.seeded = self.graph.n_landmarks
        self.registering = self.seeded > 0

    def start(self, pose: np.ndarray, cov: np.ndarray, scan: Scan) -> None:
        c = self.cfg
        if self.registering:  # seeded: the pose against the kept map, as the Localiser finds it at start
            pose, _ = self._register(pose, scan, start_min_inliers(c.loop_min_inliers, len(scan)))
        floor = np.diag([c.first_pose_floor_m**2, c.first_pose_floor_m**2, c.first_pose_floor_rad**2])
        self.k = self.graph.add_first_pose(pose, cov + floor)
        self.first_pose = pose.copy()
        self._observe(pose, np.zeros((3, 3)), scan)
        self._solve(0)

    def step(self, delta: np.ndarray, q: np.ndarray, scan: Scan,
             absolute: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """One keyframe; `absolute` = (pose, cov 3x3) of the estimator at the scan, a weak prior every n-th."""
        pose = compose(self.pose, delta)
        self.travelled_m += float(np.hypot(delta[0], delta[1]))
        matched = registered = False
        if self._back_at_start(pose):
            pose, matched = self._map_match(pose, scan)
        if self.registering and not matched:
            pose, registered = self._register(pose, scan, self.cfg.loop_min_inliers)
        self.k = self.graph.add_pose(pose, delta, q)
        c = self.cfg
        if absolute is not None and c.abs_prior_every and self.k % c.abs_prior_every == 0:
            floor = np.diag([c.first_pose_floor_m**2, c.first_pose_floor_m**2, c.first_pose_floor_rad**2])
            self.graph.add_pose_prior(self.k, absolute[0], absolute[1] * c.abs_prior_inflation**2 + floor)
        old_seen = self._observe(pose, q, scan)
        closing = matched or (self._armed and old_seen >= 3 and self.travelled_m >= self.cfg.loop_min_travel_m)
        if closing and not self._closed_pass:
            self.events["implicit_closures"] += not matched
            self.loops += 1
            self.loop_travel_m = self.travelled_m
            self._closed_pass = True
        self._solve(2 if closing or registered else 0)

    # --- per scan -------------------------------------------------------------------------------------------
    def _observe(self, pose: np.ndarray, q: np.ndarray, scan: Scan) -> int:
        """Associate the scan (graph factors, tentatives); returns how many old landmarks it re-saw."""
        c = self.cfg
        k = self.k
        gate_cov = q + np.diag([c.gate_floor_m**2, c.gate_floor_m**2, c.gate_floor_rad**2])
        unmatched = np.ones(len(scan), bool)
        old_seen = 0
        near = self._near(pose)
        if len(near) and len(scan):
            h, s, _ = predicted_measurements(pose, gate_cov, self.lm.xy[near], self.lm.cov[near])
            for i, jn in associate(mahalanobis2(scan.xy, scan.cov, h, s), c.gate_chi2):
                j = int(near[jn])
                b, r, cbr = bearing_range(scan.xy[i], scan.cov[i])
                self.graph.add_detection(k, j, b, r, cbr)
                colour_vote(self.lm.votes[j], int(scan.colour[i]), float(scan.confidence[i]))
                self.lm.sightings[j] += 1
                old_seen += self.lm.last_k[j] < k - c.loop_old_scans
                self.lm.last_k[j] = k
                unmatched[i] = False
        self._tentatives(pose, gate_cov, scan, np.flatnonzero(unmatched))
        return old_seen

    def _tentatives(self, pose: np.ndarray, gate_cov: np.ndarray, scan: Scan, idx: np.ndarray) -> None:
        c, k = self.cfg, self.k
        fresh = list(idx)
        if self.tentatives and len(idx):
            txy = np.array([t.xy for t in self.tentatives])
            tcov = np.array([t.cov for t in self.tentatives])
            h, s, _ = predicted_measurements(pose, gate_cov, txy, tcov)
            pairs = associate(mahalanobis2(scan.xy[idx], scan.cov[idx], h, s), c.gate_chi2)
            for a, tj in pairs:
                i = int(idx[a])
                t = self.tentatives[tj]
                n = len(t.sightings)
                w = to_world(pose, scan.xy[i][None])[0]
                t.xy = (t.xy * n + w) / (n + 1)
                t.cov = _world_cov(pose, scan.cov[i]) / (n + 1)
                t.sightings.append((k, *bearing_range(scan.xy[i], scan.cov[i])))
                colour_vote(t.votes, int(scan.colour[i]), float(scan.confidence[i]))
                t.last_k = k
                fresh.remove(i)
        for i in fresh:
            votes = np.zeros(N_COLOURS)
            colour_vote(votes, int(scan.colour[i]), float(scan.confidence[i]))
            self.tentatives.append(Tentative(to_world(pose, scan.xy[i][None])[0], _world_cov(pose, scan.cov[i]),
                                             [(k, *bearing_range(scan.xy[i], scan.cov[i]))], votes, k))
        keep: list[Tentative] = []
        for t in self.tentatives:
            if len(t.sightings) >= c.confirm_sightings:
                j = self.graph.add_landmark(t.xy)
                for kk, b, r, cbr in t.sightings:
                    self.graph.add_detection(kk, j, b, r, cbr)
                self.lm.add(t.xy, t.cov, t.votes, len(t.sightings), k, self.next_id)
                self.next_id += 1
                self.events["promoted"] += 1
            elif k - t.last_k > c.tentative_window_scans:
                self.events["pruned"] += 1
            else:
                keep.append(t)
        self.tentatives = keep

    def _solve(self, extra: int) -> None:
        self.graph.update(extra)
        self.pose = self.graph.pose(self.k)
        self.cov = self.graph.pose_cov(self.k)
        if self.graph.n_landmarks:
            self.lm.xy = self.graph.landmarks()

    def _near(self, pose: np.ndarray) -> np.ndarray:
        if not len(self.lm.xy):
            return np.zeros(0, int)
        d2 = ((self.lm.xy - pose[:2]) ** 2).sum(-1)
        return np.flatnonzero(d2 <= (self.cfg.max_range_m + 2.0) ** 2)

    # --- loop closure ---------------------------------------------------------------------------------------
    def _back_at_start(self, pose: np.ndarray) -> bool:
        """Near the first keyframe after a loop: the map matcher runs on every scan of this pass."""
        c = self.cfg
        d = float(np.hypot(*(pose[:2] - self.first_pose[:2])))
        if d > 2.5 * c.loop_radius_m and self.travelled_m - self.loop_travel_m >= c.loop_min_travel_m / 2:
            self._armed = True
        if self._closed_pass and d > c.loop_radius_m:
            self._armed = self._closed_pass = False
        return self._armed and self.travelled_m >= c.loop_min_travel_m and d <= c.loop_radius_m

    def _map_match(self, pose: np.ndarray, scan: Scan) -> tuple[np.ndarray, bool]:
        """Register the scan onto the old landmarks; the corrected pose becomes the keyframe's initial value."""
        c = self.cfg
        old = np.flatnonzero(np.array(self.lm.last_k) < self.k - c.loop_old_scans)
        moved = self._match(pose, scan, old, c.loop_min_inliers)
        if moved is None:
            return pose, False
        self.events["map_matches"] += 1
        return moved, True

    def _register(self, pose: np.ndarray, scan: Scan, min_inliers: int) -> tuple[np.ndarray, bool]:
        """Register the scan onto the seeded landmarks until it first succeeds (module doc)."""
        moved = self._match(pose, scan, np.arange(self.seeded), min_inliers)
        if moved is None:
            return pose, False
        self.registering = False
        self.events["registered"] += 1
        return moved, True

    def _match(self, pose: np.ndarray, scan: Scan, among: np.ndarray, min_inliers: int) -> np.ndarray | None:
        """The pose corrected by registering the scan onto the landmarks `among` near it; None without a match."""
        near = np.intersect1d(among, self._near(pose))
        if len(near) < min_inliers:
            return None
        m = match_to_map(to_world(pose, scan.xy), scan.colour, self.lm.xy[near], self.lm.colours()[near],
                         self.cfg.loop_search_m, min_inliers=min_inliers)
        return None if m is None else m.moved(pose)

    # --- output ---------------------------------------------------------------------------------------------
    def cone_map(self, with_cov: bool, min_sightings: int = 1) -> ConeMap:
        """The confirmed landmarks (marginal covariances from iSAM2 when `with_cov`, else the running ones)."""
        keep = np.flatnonzero(np.array(self.lm.sightings, dtype=int) >= min_sightings)
        if with_cov and len(keep):
            self.lm.cov = self.graph.landmark_covs()  # all at once: one sparse solve (graph.landmark_covs)
        return ConeMap(ids=np.array(self.lm.ids, dtype=np.uint32)[keep], xy=self.lm.xy[keep].copy(),
                       cov=self.lm.cov[keep].copy(),
                       colour=self.lm.colours()[keep] if len(keep) else np.zeros(0, np.uint8),
                       sightings=np.array(self.lm.sightings, dtype=np.uint32)[keep])

    def freeze(self) -> ConeMap:
        """Polish the graph and return the map to localise against. The pose's covariance is this scan's (from
        `_solve`): asked again after the forced relinearisations, iSAM2 rebuilds its caches for it (~25 ms CPU
        on the bench's lap, issue #15), to change it by the polish's few millimetres."""
        self.graph.update(self.cfg.freeze_iterations)
        self.pose = self.graph.pose(self.k)
        self.lm.xy = self.graph.landmarks()
        self._merge_duplicates()
        return self.cone_map(with_cov=True, min_sightings=self.cfg.min_sightings)

    def _merge_duplicates(self) -> None:
        """Landmarks closer than `merge_m` are one cone seen twice: the more-seen one takes the other's votes."""
        n = self.lm.sightings
        for a, b in sorted(cKDTree(self.lm.xy).query_pairs(self.cfg.merge_m)) if len(self.lm.xy) > 1 else ():
            keep, drop = (a, b) if n[a] >= n[b] else (b, a)
            if n[drop] and n[keep]:
                n[keep] += n[drop]
                self.lm.votes[keep] = self.lm.votes[keep] + self.lm.votes[drop]
                n[drop] = 0
                self.events["merged"] += 1


def _world_cov(pose: np.ndarray, cov_body: np.ndarray) -> np.ndarray:
    r = rot(pose[2])
    return r @ cov_body @ r.T
