"""The cone pipeline of one scan (pure numpy): range image -> body points -> motion correction -> ground
removal -> clustering -> ground points restored near clusters -> cone model check -> colour -> position and
covariance. `ConePipeline.process` does it all; each step lives in its own module.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.lidar.cluster import ClusterParams, grid_cells, grid_clusters, kdtree_clusters
from services.lidar.colour import ColourParams, class_scores, decide
from services.lidar.cone_model import ConeCheck, PositionNoise, axis_offsets, check_clusters, position_covariance
from services.lidar.ground import GroundParams, bin_index, segment_ground
from services.lidar.motion import ColumnMotion
from services.lidar.ouster_meta import SensorInfo
from services.lidar.ouster_xyz import XyzLut

_NEIGHBOURS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)]


@dataclass(frozen=True)
class PipelineParams:
    min_range_m: float = 0.8  # nearer returns are the car itself
    max_range_m: float = 40.0
    max_height_m: float = 1.5  # non-ground points above this (over the local ground) are not clustered
    restore_radius_m: float = 0.22  # ground points this close to a cluster's centroid rejoin it ...
    restore_min_height_m: float = 0.025  # ... if they are this much above the ground level
    ground: GroundParams = field(default_factory=GroundParams)
    cluster: ClusterParams = field(default_factory=ClusterParams)
    check: ConeCheck = field(default_factory=ConeCheck)
    colour: ColourParams = field(default_factory=ColourParams)
    noise: PositionNoise = field(default_factory=PositionNoise)

    def __post_init__(self) -> None:
        if not 0 <= self.min_range_m < self.max_range_m or self.max_height_m <= 0:
            raise ValueError(f"bad pipeline ranges {self.min_range_m}..{self.max_range_m}")


@dataclass(frozen=True, eq=False)
class ScanCones:
    """Cones of one scan in body at the reference stamp, and the corrected non-ground points."""

    xy: np.ndarray  # (K, 2)
    cov: np.ndarray  # (K, 2, 2)
    colour: np.ndarray  # (K,) u1
    confidence: np.ndarray  # (K,) f4
    points: np.ndarray  # (K,) u2
    scores: np.ndarray  # (K, C) tempered class log-likelihoods of this scan (colour.class_scores)
    obstacles: np.ndarray  # (M, 3) non-ground points in body (motion corrected)
    obstacle_refl: np.ndarray  # (M,)
    obstacle_ring: np.ndarray  # (M,)
    obstacle_col: np.ndarray  # (M,) measurement column
    n_points: int
    n_ground: int
    n_clusters: int


def _cluster_sums(label: np.ndarray, k: int, *values: np.ndarray) -> list[np.ndarray]:
    return [np.bincount(label, weights=v, minlength=k) for v in values]


class ConePipeline:
    """Per sensor geometry and mounting (rotation = sensor axes in body, xyz = its origin in body)."""

    def __init__(self, info: SensorInfo, mount_xyz: np.ndarray, mount_rotation: np.ndarray, ground_z: float,
                 params: PipelineParams | None = None) -> None:
        self.params = params or PipelineParams()
        self.info = info
        self.h, self.w = info.pixels_per_column, info.columns_per_frame
        lut = XyzLut(info)
        rot = np.asarray(mount_rotation, float)
        self.sensor_xyz = np.asarray(mount_xyz, float).reshape(3)
        self.sensor_xy = self.sensor_xyz[:2].copy()
        self.ground_z = float(ground_z)
        # float32 tables: half the memory traffic of the per-scan gathers, 4 um resolution at 40 m
        self._dir = (lut.direction @ rot.T).reshape(-1, 3).astype(np.float32)
        self._off = (lut.offset @ rot.T + self.sensor_xyz).reshape(-1, 3).astype(np.float32)
        self._az = np.arctan2(self._dir[:, 1], self._dir[:, 0])
        pix = np.arange(self.h * self.w)
        self._col = pix % self.w
        self._ring = (pix // self.w).astype(np.uint16)
        self.d_az = 2 * np.pi / self.w
        alt = np.deg2rad(np.asarray(info.beam_altitude_angles))
        self.d_el = float(np.abs(np.diff(np.sort(alt))).mean()) if self.h > 1 else 0.01

    # --- steps -------------------------------------------------------------------------------------------
    def points(self, range_mm: np.ndarray, motion: ColumnMotion | None) -> tuple[np.ndarray, np.ndarray]:
        """Returns in range -> (pixel indices (N,), body points (N, 3) moved to the reference stamp)."""
        p = self.params
        r = range_mm.reshape(-1)
        idx = np.flatnonzero((r >= p.min_range_m * 1000) & (r <= p.max_range_m * 1000))
        xyz = self._dir[idx] * r[idx, None].astype(np.float32) + self._off[idx]
        if motion is not None:
            xyz = motion.apply(xyz, self._col[idx])
        return idx, xyz

    def clusters(self, xy: np.ndarray) -> tuple[np.ndarray, int, np.ndarray | None]:
        c = self.params.cluster
        if c.method == "kdtree":
            labels, k = kdtree_clusters(xy, c.cell_m)
            return labels, k, None
        return grid_clusters(c, xy, self.sensor_xy)

    def _restore(self, xy_ground: np.ndarray, image: np.ndarray | None, centroid: np.ndarray,
                 k: int) -> np.ndarray:
        """Cluster label (or -1) of each candidate ground point near a cluster."""
        if len(xy_ground) == 0 or k == 0:
            return np.full(len(xy_ground), -1, np.intp)
        c = self.params.cluster
        if image is None:  # kdtree clustering: nearest centroid
            from scipy.spatial import cKDTree
            d, lab = cKDTree(centroid).query(xy_ground, distance_upper_bound=self.params.restore_radius_m)
            return np.where(np.isfinite(d), lab, -1)
        i, j, n = grid_cells(c, xy_ground, self.sensor_xy)
        best = np.zeros(len(i), np.intp)
        for di, dj in _NEIGHBOURS:
            best = np.maximum(best, image[np.clip(i + di, 0, n - 1), np.clip(j + dj, 0, n - 1)])
        lab = best - 1
        ok = lab >= 0
        d = np.full(len(lab), np.inf)
        d[ok] = np.hypot(*(xy_ground[ok] - centroid[lab[ok]]).T)
        return np.where(d <= self.params.restore_radius_m, lab, -1)

    # --- all of it ---------------------------------------------------------------------------------------
    def process(self, range_mm: np.ndarray, reflectivity: np.ndarray,
                motion: ColumnMotion | None = None) -> ScanCones:
        p = self.params
        idx, xyz = self.points(range_mm, motion)
        rel = xyz[:, :2] - self.sensor_xy
        bins = bin_index(p.ground, self._az[idx], np.hypot(rel[:, 0], rel[:, 1]))
        ground, grid = segment_ground(p.ground, xyz[:, 2], bins, self.ground_z, self.sensor_xy)
        height = xyz[:, 2] - grid.level[bins]
        ng = np.flatnonzero(~ground & (height < p.max_height_m))
        labels, k, image = self.clusters(xyz[ng, :2])
        refl_all = reflectivity.reshape(-1)[idx]
        obstacles = dict(obstacles=xyz[ng], obstacle_refl=refl_all[ng], obstacle_ring=self._ring[idx[ng]],
                         obstacle_col=self._col[idx[ng]], n_points=len(idx), n_ground=int(ground.sum()),
                         n_clusters=k)
        if k == 0:
            return _empty(**obstacles)
        n0 = np.bincount(labels, minlength=k).astype(float)
        sx, sy = _cluster_sums(labels, k, xyz[ng, 0], xyz[ng, 1])
        centroid = np.column_stack([sx / n0, sy / n0])
        cand = np.flatnonzero(ground & (height > p.restore_min_height_m))
        back = self._restore(xyz[cand, :2], image, centroid, k)
        extra = cand[back >= 0]
        members = np.concatenate([ng, extra])
        lab = np.concatenate([labels, back[back >= 0]])
        return self._cones(xyz[members], refl_all[members], self._col[idx[members]], lab, k, grid, obstacles)

    def _cones(self, pts: np.ndarray, refl: np.ndarray, col: np.ndarray, lab: np.ndarray, k: int, grid,
               obstacles: dict) -> ScanCones:
        p = self.params
        n = np.bincount(lab, minlength=k).astype(float)
        sx, sy = _cluster_sums(lab, k, pts[:, 0], pts[:, 1])
        centroid = np.column_stack([sx / n, sy / n])
        level = grid.level_at(centroid)
        h = pts[:, 2] - level[lab]
        # per cluster extrema by one sort + reduceat (np.maximum.at is ~10x slower); every label has points
        order = np.argsort(lab, kind="stable")
        starts = np.concatenate([[0], np.cumsum(n[:-1])]).astype(np.intp)
        radius = np.maximum.reduceat(np.hypot(*(pts[:, :2] - centroid[lab]).T)[order], starts)
        top = np.maximum.reduceat(h[order], starts)
        bottom = np.minimum.reduceat(h[order], starts)
        n_cols = np.bincount(np.unique(lab * self.w + col) // self.w, minlength=k)
        dist = np.hypot(*(centroid - self.sensor_xy).T)
        ok = check_clusters(p.check, n, dist, radius, top, bottom, self.d_az, self.d_el)
        keep = np.flatnonzero(ok)
        if keep.size == 0:
            return _empty(**obstacles)
        remap = np.full(k, -1, np.intp)
        remap[keep] = np.arange(keep.size)
        sel = remap[lab] >= 0
        lab2 = remap[lab[sel]]
        kk = keep.size
        scores, n_sel = class_scores(p.colour, lab2, kk, h[sel], refl[sel])
        codes, conf, p_big = decide(p.colour, scores, n_sel)
        # axis correction: each point pushed away from the sensor by pi/4 r(h), then the mean
        q = pts[sel, :2]
        ray = q - self.sensor_xy
        ray /= np.maximum(np.hypot(ray[:, 0], ray[:, 1]), 1e-6)[:, None]
        shifted = q + ray * axis_offsets(h[sel], p_big[lab2] > 0.5)[:, None]
        nk = n[keep]
        cx, cy = _cluster_sums(lab2, kk, shifted[:, 0], shifted[:, 1])
        xy = np.column_stack([cx / nk, cy / nk])
        cov = position_covariance(xy, self.sensor_xy, nk, n_cols[keep], self.d_az, p.noise)
        return ScanCones(xy=xy, cov=cov, colour=codes, confidence=conf,
                         points=np.minimum(nk, 65535).astype(np.uint16), scores=scores, **obstacles)


def _empty(**obstacles: object) -> ScanCones:
    return ScanCones(xy=np.zeros((0, 2)), cov=np.zeros((0, 2, 2)), colour=np.zeros(0, np.uint8),
                     confidence=np.zeros(0, np.float32), points=np.zeros(0, np.uint16), scores=np.zeros((0, 0)),
                     **obstacles)
