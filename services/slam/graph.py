"""The gtsam factor graph of the mapping phase, solved incrementally with iSAM2.

Variables: X(k) a Pose2 per keyframe, L(j) a Point2 per confirmed cone. Factors: a prior on the first pose
(and on each landmark of a map kept from a previous process: services/slam/core.py, restart), BetweenFactorPose2
for the relative motion between consecutive keyframes (Gaussian), BearingRangeFactor2D per detection (robust:
Huber on the whitened error, so a wrong association pulls linearly, not quadratically).
Every factor and initial value is also kept, so the same graph can be solved in batch (Levenberg-Marquardt)
as a reference.

Work per call is counted (`work`: iSAM2 updates, forced relinearisations, marginal covariances) so that tests can
bound the work per scan without timing it (issue #15). The landmarks' marginal covariances for a frozen map come
from one sparse solve (`landmark_covs`), not one iSAM2 `marginalCovariance` per landmark: on the autocross lap's
graph (290 poses, 174 landmarks) that was 0.63 s of CPU in the scan that froze the map, now ~0.06 s.
"""

from __future__ import annotations

import math
from collections import Counter

import gtsam
import numpy as np
import scipy.linalg
import scipy.sparse
from gtsam.symbol_shorthand import L, X

from services.slam.blas import one_blas_thread

# the pose block of the information matrix is block-tridiagonal (odometry between consecutive keyframes, unary
# priors): bandwidth 5 for Pose2; a wider band (another kind of pose-pose factor) takes iSAM2's marginals instead
MAX_POSE_BAND = 5


def bearing_range(xy: np.ndarray, cov: np.ndarray) -> tuple[float, float, np.ndarray]:
    """A body-frame detection (x, y) with cartesian covariance -> bearing, range and their covariance."""
    x, y = float(xy[0]), float(xy[1])
    r = math.hypot(x, y)
    j = np.array([[-y / (r * r), x / (r * r)], [x / r, y / r]])
    return math.atan2(y, x), r, j @ cov @ j.T


class SlamGraph:
    def __init__(self, huber_k: float = 1.345, relinearize_threshold: float = 0.01, relinearize_skip: int = 1
                 ) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = relinearize_skip
        self.isam = gtsam.ISAM2(params)
        self.huber = gtsam.noiseModel.mEstimator.Huber.Create(huber_k)
        self.all_factors = gtsam.NonlinearFactorGraph()
        self.all_initial = gtsam.Values()
        self._factors = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self.n_poses = 0
        self.n_landmarks = 0
        self.estimate = gtsam.Values()
        self.work: Counter[str] = Counter()  # updates, forced_relinearisations, marginals, batch_marginals

    # --- building ---------------------------------------------------------------------------------------------
    def add_first_pose(self, pose: np.ndarray, cov: np.ndarray) -> int:
        self._insert(X(0), gtsam.Pose2(*pose))
        self._add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*pose), gtsam.noiseModel.Gaussian.Covariance(cov)))
        self.n_poses = 1
        return 0

    def add_pose(self, initial: np.ndarray, delta: np.ndarray, cov: np.ndarray) -> int:
        """A new keyframe linked to the previous one by the relative motion `delta` (in the previous frame)."""
        k = self.n_poses
        self._insert(X(k), gtsam.Pose2(*initial))
        self._add(gtsam.BetweenFactorPose2(X(k - 1), X(k), gtsam.Pose2(*delta),
                                           gtsam.noiseModel.Gaussian.Covariance(cov)))
        self.n_poses += 1
        return k

    def add_pose_prior(self, k: int, pose: np.ndarray, cov: np.ndarray) -> None:
        """An absolute pose measurement of keyframe k (the estimator's GNSS-anchored pose)."""
        self._add(gtsam.PriorFactorPose2(X(k), gtsam.Pose2(*pose), gtsam.noiseModel.Gaussian.Covariance(cov)))

    def add_landmark(self, initial: np.ndarray, prior_cov: np.ndarray | None = None) -> int:
        """A new landmark L(j); with `prior_cov` also a prior on it at `initial` (a map kept from before)."""
        j = self.n_landmarks
        self._insert(L(j), gtsam.Point2(*initial))
        if prior_cov is not None:
            self._add(gtsam.PriorFactorPoint2(L(j), gtsam.Point2(*initial),
                                              gtsam.noiseModel.Gaussian.Covariance(prior_cov)))
        self.n_landmarks += 1
        return j

    def add_detection(self, k: int, j: int, bearing: float, rng: float, cov: np.ndarray) -> None:
        noise = gtsam.noiseModel.Robust.Create(self.huber, gtsam.noiseModel.Gaussian.Covariance(cov))
        self._add(gtsam.BearingRangeFactor2D(X(k), L(j), gtsam.Rot2(bearing), rng, noise))

    def _add(self, f: gtsam.NonlinearFactor) -> None:
        self._factors.add(f)
        self.all_factors.add(f)

    def _insert(self, key: int, v: object) -> None:
        self._values.insert(key, v)
        self.all_initial.insert(key, v)

    # --- solving ----------------------------------------------------------------------------------------------
    def update(self, extra_iterations: int = 0) -> None:
        """Feed what was added since the last call to iSAM2 (plus extra steps that force relinearisation)."""
        self.isam.update(self._factors, self._values)
        self.work["updates"] += 1
        newest = gtsam.KeyGroupMap()  # a forced relinearisation re-orders the whole tree: keep the newest pose at
        if self.n_poses:  # its root, else its marginal (every scan's pose covariance) costs ~20 ms after (#15)
            newest.insert2(X(self.n_poses - 1), 1)
        for _ in range(extra_iterations):
            self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], newest, None, None, True)
        self.work["forced_relinearisations"] += extra_iterations
        self._factors = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self.estimate = self.isam.calculateEstimate()

    def pose(self, k: int) -> np.ndarray:
        p = self.estimate.atPose2(X(k))
        return np.array([p.x(), p.y(), p.theta()])

    def pose_cov(self, k: int) -> np.ndarray:
        self.work["marginals"] += 1
        return np.asarray(self.isam.marginalCovariance(X(k)))

    def landmarks(self) -> np.ndarray:
        """(n_landmarks, 2) current estimates, in landmark index order."""
        return landmarks_of(self.estimate, self.n_landmarks)

    def landmark_cov(self, j: int) -> np.ndarray:
        self.work["marginals"] += 1
        return np.asarray(self.isam.marginalCovariance(L(j)))

    def landmark_covs(self) -> np.ndarray:
        """(n_landmarks, 2, 2) marginal covariances of every landmark at iSAM2's linearisation point, at once.

        The information matrix H = J^T J of the linearised graph, landmarks first (gtsam's key order: 'l' < 'x');
        the poses are eliminated by a banded Cholesky solve (their block is block-tridiagonal) and the landmarks'
        Schur complement inverted densely: O(poses + landmarks^3) instead of one Bayes-tree query per landmark."""
        nl, npz = 2 * self.n_landmarks, 3 * self.n_poses
        if not nl:
            return np.zeros((0, 2, 2))
        jac = self.isam.getFactorsUnsafe().linearize(self.isam.getLinearizationPoint()).sparseJacobian_()
        rows, cols = jac[0].astype(np.int64) - 1, jac[1].astype(np.int64) - 1  # 1-based; the last column is b
        if int(cols.max()) != nl + npz:  # not every variable in the graph's factors: iSAM2's own marginals
            return np.array([self.landmark_cov(j) for j in range(self.n_landmarks)])
        keep = cols < nl + npz
        a = scipy.sparse.csc_matrix((jac[2][keep], (rows[keep], cols[keep])), shape=(int(rows.max()) + 1, nl + npz))
        h = (a.T @ a).tocsc()
        h_ll, h_pl, h_pp = h[:nl, :nl].toarray(), h[nl:, :nl], h[nl:, nl:]
        band = _bandwidth(h_pp)
        if band > MAX_POSE_BAND:
            return np.array([self.landmark_cov(j) for j in range(self.n_landmarks)])
        self.work["batch_marginals"] += 1
        ab = np.zeros((band + 1, npz))  # upper banded storage for solveh_banded
        for u in range(band + 1):
            ab[band - u, u:] = h_pp.diagonal(u)
        with one_blas_thread():
            schur = h_ll - h_pl.T @ scipy.linalg.solveh_banded(ab, h_pl.toarray())
            chol, info = scipy.linalg.lapack.dpotrf(schur, lower=0)
            if info == 0:
                inv, info = scipy.linalg.lapack.dpotri(chol, lower=0)  # the upper triangle of schur^-1
        if info != 0:  # not positive definite (cannot happen for a graph iSAM2 solved): its own marginals
            return np.array([self.landmark_cov(j) for j in range(self.n_landmarks)])
        i = np.arange(self.n_landmarks) * 2
        out = np.empty((self.n_landmarks, 2, 2))
        out[:, 0, 0], out[:, 1, 1] = inv[i, i], inv[i + 1, i + 1]
        out[:, 0, 1] = out[:, 1, 0] = inv[i, i + 1]
        return out

    def batch_solve(self, max_iterations: int = 100) -> gtsam.Values:
        """Levenberg-Marquardt over the whole graph from the initial values (the reference solution)."""
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        return gtsam.LevenbergMarquardtOptimizer(self.all_factors, self.all_initial, params).optimize()


def _bandwidth(m: scipy.sparse.spmatrix) -> int:
    coo = m.tocoo()
    return int(np.abs(coo.row - coo.col).max()) if coo.nnz else 0


def landmarks_of(values: gtsam.Values, n: int) -> np.ndarray:
    return np.array([values.atPoint2(L(j)) for j in range(n)], dtype=float).reshape(n, 2)


def poses_of(values: gtsam.Values, n: int) -> np.ndarray:
    out = np.empty((n, 3))
    for k in range(n):
        p = values.atPose2(X(k))
        out[k] = (p.x(), p.y(), p.theta())
    return out
