"""The EKF of thesis 4.2/4.3: predict with the IMU as input, updates (Joseph-form values), chi-square gating and a
robust re-admission rule for heavy-tailed outliers.

Robustness: a measurement whose NIS exceeds the chi-square gate of its kind is rejected (a GNSS multipath
jump leaves the state untouched). A sensor whose measurements are rejected `readmit_after` times in a row is
more likely right than the filter (a real step after an outage, a filter that drifted): the next rejected one
is then applied after inflating the covariance of the states it observes by NIS/gate, which brings the NIS
back to the gate and lets the filter jump to the measurement; any accept resets the count, so one sensor can
inflate P at most once per readmit_after + 1 measurements.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.special import chdtri  # scipy.stats would add ~2 s to the service's start

from services.common.angles import wrap
from services.estimator.ekf_model import (
    ANGULAR,
    MEAS_DIM,
    TH,
    YR,
    ProcessNoise,
    SensorMount,
    StateLayout,
    discrete_step,
    measure,
    yaw_rate_noise,
)

WRAP_SAFE = 3.0  # rad: a heading inside +-WRAP_SAFE after a small correction needs no wrap


class EkfError(ValueError):
    """Bad input to the filter (shapes, non-finite values, unknown kind)."""


@dataclass(frozen=True)
class GatingConfig:
    """Chi-square gate probability and re-admission count (EstimatorSettings' gate_probability, readmit_after),
    optionally per measurement kind."""

    probability: float
    readmit_after: int
    per_kind_probability: Mapping[str, float] = field(default_factory=dict)
    per_kind_readmit: Mapping[str, int] = field(default_factory=dict)

    def gate(self, kind: str, dim: int) -> float:
        p = self.per_kind_probability.get(kind, self.probability)
        if not 0.0 < p < 1.0:
            return math.inf
        return float(chdtri(dim, 1.0 - p))  # chi2.ppf(p, dim)

    def readmit(self, kind: str) -> int:
        return self.per_kind_readmit.get(kind, self.readmit_after)


class UpdateResult(NamedTuple):  # a NamedTuple: built once per update, several times cheaper than a dataclass
    accepted: bool
    nis: float
    readmitted: bool = False


class Ekf:
    """State x (6, + 1 with `gyro_bias`, + 2 with `gnss_bias`: StateLayout), covariance P;
    predict(dt, accel) and update(kind, z, R, mount)."""

    # rejections: consecutive gated measurements per sensor name; replaced on change, never mutated

    def __init__(
        self,
        noise: ProcessNoise,
        gating: GatingConfig,
        gyro_bias: bool,
        max_dt_s: float,
        gnss_bias: bool,
    ) -> None:
        self.noise = noise
        self.gating = gating
        self.layout = StateLayout(gyro_bias, gnss_bias)
        self.dim = self.layout.dim
        self._bg = self.layout.bg
        if gnss_bias and not (self.noise.gnss_bias_sigma > 0.0 and self.noise.gnss_bias_tau_s > 0.0):
            raise EkfError("the GNSS bias state needs a positive sigma and tau")
        self.max_dt_s = max_dt_s
        self.x = np.zeros(self.dim)
        self.P = np.eye(self.dim)
        self.rejections: dict[str, int] = {}
        self._eye = np.eye(self.dim)
        self._f = np.eye(self.dim)
        self._half_q: dict[tuple[float, float], tuple[np.ndarray, float, np.ndarray]] = {}
        self._gates = {k: self.gating.gate(k, m) for k, m in MEAS_DIM.items()}
        self._readmit = {k: self.gating.readmit(k) for k in MEAS_DIM}
        self._gate_yaw = self._gates["yaw_rate"]
        self.last_f: np.ndarray = self._eye.copy()

    def reset(self, x: np.ndarray, p: np.ndarray) -> None:
        x = np.asarray(x, dtype=float).copy()
        p = np.asarray(p, dtype=float).copy()
        if x.shape != (self.dim,) or p.shape != (self.dim, self.dim):
            raise EkfError(f"reset needs x ({self.dim},) and P ({self.dim},{self.dim})")
        x[TH] = wrap(x[TH])
        self.x, self.P = x, 0.5 * (p + p.T)
        self.rejections = {}

    # ------------------------------------------------------------ predict

    def predict(self, dt_s: float, accel_xy: tuple[float, float], record_f: bool = False,
                yaw_noise_s: float = 0.0) -> None:
        """Propagate over dt_s (split into steps of at most max_dt_s) with accel held constant, then add the
        yaw-rate noise of a gyro interval of yaw_noise_s (ekf_model.yaw_rate_noise; the caller says when an
        interval ends: FusionCore at each gyro sample).

        With record_f the transition of the whole interval is kept in `last_f` (for the RTS smoother).
        """
        if not 0.0 <= dt_s < math.inf:  # NaN fails too
            raise EkfError(f"predict needs dt >= 0, got {dt_s}")
        if dt_s == 0.0:
            if record_f:
                self.last_f = self._eye.copy()
            if yaw_noise_s > 0.0:
                self.P = self.P + yaw_rate_noise(self.dim, yaw_noise_s, self.noise.q_r)
            return
        steps = 1 if dt_s <= self.max_dt_s else math.ceil(dt_s / self.max_dt_s - 1e-9)
        h = dt_s / steps
        cached = self._half_q.get((h, yaw_noise_s))
        if cached is None:  # cached per step and gyro interval (periods repeat)
            cached = self._noise_terms(h, yaw_noise_s)
        half, decay, tail = cached  # tail: half + the yaw-rate noise, added after the last step
        # never mutate self.x / self.P in place: callers may hold them (snapshots)
        x, p, f = self.x, self.P, self._f
        if steps == 1 and not record_f:
            x, f = discrete_step(x, accel_xy, h, f, decay)
            p = f @ (p + half) @ f.T
            p += tail
            self.x, self.P = x, p
            return
        f_total = self._eye.copy() if record_f else None
        for i in range(steps):
            x, f = discrete_step(x, accel_xy, h, f, decay)
            p = f @ (p + half) @ f.T
            p += tail if i == steps - 1 else half
            if f_total is not None:
                f_total = f @ f_total
        self.x, self.P = x, p
        if f_total is not None:
            self.last_f = f_total

    def _noise_terms(self, h: float, yaw_noise_s: float) -> tuple[np.ndarray, float, np.ndarray]:
        """(Qc h / 2 as a matrix, the GNSS bias decay over h, the same + the yaw-rate noise of the interval)."""
        if len(self._half_q) >= 512:
            self._half_q.clear()
        half = np.diag(self.noise.half_q(self.dim, h))
        tail = half + yaw_rate_noise(self.dim, yaw_noise_s, self.noise.q_r) if yaw_noise_s > 0.0 else half
        terms = self._half_q[(h, yaw_noise_s)] = (half, self.noise.gnss_decay(h), tail)
        return terms

    # ------------------------------------------------------------ update

    def innovation(
        self, kind: str, z: np.ndarray, mount: SensorMount
    ) -> tuple[np.ndarray, np.ndarray]:
        """(residual y = z - h(x), H), y wrapped for angular kinds."""
        z_hat, h = measure(kind, self.x, mount)
        y = z - z_hat
        i = ANGULAR.get(kind)
        if i is not None:
            y[i] = wrap(y[i])
        return y, h

    def update(
        self, kind: str, z: np.ndarray, r: np.ndarray, mount: SensorMount
    ) -> UpdateResult:
        """Gated update (the Joseph form's value for the optimal gain); R is the m x m measurement covariance."""
        y, h = self.innovation(kind, z, mount)
        if h.shape[0] == 1:
            return self._update_scalar(kind, float(y[0]), h[0], float(r[0, 0]), mount)
        p = self.P
        pht = p @ h.T
        s_inv, nis = _inv_nis(h @ pht + r, y)
        readmitted = self._gate(kind, mount, nis)
        if readmitted is None:
            return UpdateResult(False, nis)
        if readmitted:
            p = self._inflate(p, h, nis, kind)
            pht = p @ h.T
            s_inv, _ = _inv_nis(h @ pht + r, y)
        k = pht @ s_inv
        x = self.x + k @ y
        # for the optimal gain the Joseph form equals P - K S K^T = P - K (P H^T)^T; symmetrised on commit
        p = p - k @ pht.T
        self._commit(x, p)
        return UpdateResult(True, nis, readmitted)

    def update_yaw_rate(self, z: float, r: float, mount: SensorMount) -> UpdateResult:
        """The gyro's z = r (+ b_g) update (the most frequent one) without building H: P h is a column."""
        p = self.P
        x = self.x
        bg = self._bg
        if bg >= 0:
            y = z - x[YR] - x[bg]
            u = p[:, YR] + p[:, bg]
            s = float(u[YR] + u[bg]) + r
        else:
            y = z - x[YR]
            u = p[:, YR]
            s = float(u[YR]) + r
        nis = y * y / s
        # the common case inline (accepted, no rejection run to reset); the rest as _gate
        if nis <= self._gate_yaw and not self.rejections.get(mount.name):
            readmitted: bool | None = False
        else:
            readmitted = self._gate("yaw_rate", mount, nis)
        if readmitted is None:
            return UpdateResult(False, nis)
        if readmitted:
            h = np.zeros(self.dim)
            h[YR] = 1.0
            if bg >= 0:
                h[bg] = 1.0
            return self._update_scalar("yaw_rate", y, h, r, mount, nis)
        sq = math.sqrt(s)
        w = u * (1.0 / sq)  # K = w / sqrt(s): P - K S K^T = P - w w^T, exactly symmetric
        self.P = p - np.multiply.outer(w, w)
        x = x + w * (y / sq)
        th = float(x[TH])
        if not -WRAP_SAFE < th < WRAP_SAFE:  # the correction is tiny: only near +-pi can it leave the range
            x[TH] = wrap(th)
        self.x = x
        return UpdateResult(True, nis)

    def _update_scalar(
        self, kind: str, y: float, h: np.ndarray, r: float, mount: SensorMount, readmit_nis: float | None = None
    ) -> UpdateResult:
        """m = 1 with vectors only: u = P h, s = h u + r, k = u / s. For this (optimal) gain the Joseph form
        (I - k h)P(I - k h)^T + r k k^T equals P - u u^T / s, computed as P - w w^T with w = u / sqrt(s), which
        keeps P exactly symmetric (and PSD up to rounding) with one outer product."""
        p = self.P
        u = p @ h
        s = float(u @ h) + r
        nis = y * y / s
        if readmit_nis is None:
            readmitted = self._gate(kind, mount, nis)
            if readmitted is None:
                return UpdateResult(False, nis)
        else:  # already gated by the caller: a re-admission
            nis, readmitted = readmit_nis, True
        if readmitted:
            p = self._inflate(p, h[None, :], nis, kind)
            u = p @ h
            s = float(u @ h) + r
        sq = math.sqrt(s)
        w = u * (1.0 / sq)  # k = w / sqrt(s)
        p = p - np.multiply.outer(w, w)  # exactly symmetric when P is
        x = self.x + w * (y / sq)
        if w[TH] != 0.0:
            x[TH] = wrap(x[TH])
        self.x, self.P = x, p
        return UpdateResult(True, nis, readmitted)

    def _gate(self, kind: str, mount: SensorMount, nis: float) -> bool | None:
        """None: rejected; False: accepted; True: accepted as a re-admission (inflate first)."""
        name = mount.name
        rej = self.rejections
        if nis <= self._gates[kind]:
            if rej.get(name):
                self._set_rejections(name, 0)
            return False
        count = rej.get(name, 0) + 1
        limit = self._readmit[kind]
        if limit <= 0 or count <= limit or not math.isfinite(nis):
            self._set_rejections(name, count)
            return None
        self._set_rejections(name, 0)
        return True

    def _set_rejections(self, name: str, count: int) -> None:
        """Copy on write: snapshots share the dict, so it is replaced, never changed in place."""
        rej = dict(self.rejections)
        rej[name] = count
        self.rejections = rej

    def _inflate(self, p: np.ndarray, h: np.ndarray, nis: float, kind: str) -> np.ndarray:
        """The sensor disagrees persistently: trust it once, inflating the variance of the states it observes
        (D P D, D = sqrt(NIS/gate) there, PSD kept) so that its NIS comes down to about the gate."""
        d = np.where(np.any(h != 0.0, axis=0), math.sqrt(nis / self._gates[kind]), 1.0)
        return p * np.multiply.outer(d, d)

    def _commit(self, x: np.ndarray, p: np.ndarray) -> None:
        x[TH] = wrap(x[TH])
        self.x = x
        p += p.T
        p *= 0.5
        self.P = p


def _inv_nis(s: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """(S^-1, y^T S^-1 y) of an m x m innovation covariance; m = 2 in plain floats (no LAPACK call)."""
    if s.shape[0] == 2:
        (a, b), (c, d) = s.tolist()
        y0, y1 = y.tolist()
        det = a * d - b * c
        i00, i01, i10, i11 = d / det, -b / det, -c / det, a / det
        nis = y0 * (i00 * y0 + i01 * y1) + y1 * (i10 * y0 + i11 * y1)
        return np.array([[i00, i01], [i10, i11]]), nis
    s_inv = np.linalg.inv(s)
    return s_inv, float(y @ s_inv @ y)
