"""Euclidean clustering of the non-ground points in the ground plane.

`grid_clusters`: occupancy on a dense xy grid (cell `cell_m`), 8-connected components (scipy.ndimage.label):
points in touching cells join, so points closer than one cell always join and points farther than two
cells never do. `kdtree_clusters` is the reference (DBSCAN with min_samples = 1, i.e. single linkage at
radius eps, via cKDTree pairs and graph components); the benchmark runs both on the same points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

_EIGHT = np.ones((3, 3), dtype=bool)


@dataclass(frozen=True)
class ClusterParams:
    cell_m: float = 0.15
    extent_m: float = 40.0  # the grid spans +-extent around the sensor
    method: str = "grid"  # grid | kdtree

    def __post_init__(self) -> None:
        if not (0 < self.cell_m < self.extent_m) or self.method not in ("grid", "kdtree"):
            raise ValueError(f"bad cluster parameters {self}")


def grid_cells(p: ClusterParams, xy: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Cell row/col of each point (clipped into the grid) and the grid size."""
    n = int(np.ceil(2 * p.extent_m / p.cell_m))
    ij = np.floor((xy - centre + p.extent_m) / p.cell_m).astype(np.intp)
    np.clip(ij, 0, n - 1, out=ij)
    return ij[:, 0], ij[:, 1], n


def grid_clusters(p: ClusterParams, xy: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
    """Labels (N,) in 0..K-1, K, and the label image (0 = empty, k + 1 = cluster k)."""
    i, j, n = grid_cells(p, xy, centre)
    occ = np.zeros((n, n), dtype=bool)
    occ[i, j] = True
    image, k = ndimage.label(occ, structure=_EIGHT)
    return image[i, j] - 1, int(k), image


def kdtree_clusters(xy: np.ndarray, eps: float) -> tuple[np.ndarray, int]:
    """Single-linkage clusters at radius eps: labels (N,) in 0..K-1 and K."""
    n = len(xy)
    if n == 0:
        return np.zeros(0, np.intp), 0
    pairs = cKDTree(xy).query_pairs(eps, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    k, labels = connected_components(graph, directed=False)
    return labels.astype(np.intp), int(k)
