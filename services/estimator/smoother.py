"""Offline Rauch-Tung-Striebel smoother over the same event sequence as the causal filter.

Forward: the events, sorted as FusionCore sorts them, run through a FusionCore that records per event
x_pred, P_pred, F (previous posterior -> this prediction), x_filt, P_filt. Backward:
C_k = P_filt_k F_{k+1}^T P_pred_{k+1}^-1, x_s_k = x_filt_k + C_k (x_s_{k+1} - x_pred_{k+1}),
P_s_k = P_filt_k + C_k (P_s_{k+1} - P_pred_{k+1}) C_k^T, heading differences wrapped. The result bounds what
a causal filter with the same models can approach.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.common.angles import wrap
from services.estimator.ekf_model import TH
from services.estimator.fusion import FusionConfig, FusionCore, FusionError


@dataclass(frozen=True)
class Smoothed:
    stamps: np.ndarray  # (N,) int64 event stamps (ns), from initialisation on
    kinds: list[str]
    x: np.ndarray  # (N, n) smoothed states
    P: np.ndarray  # (N, n, n)
    x_filt: np.ndarray  # (N, n) forward (causal) posteriors at the same events
    P_filt: np.ndarray


def rts_smooth(events: Iterable[tuple], config: FusionConfig) -> Smoothed:
    """Smooth an event stream: ("imu", stamp, accel_xy, gyro_z) or (kind, stamp, z, R, sensor_params)."""
    by_key: dict[tuple, tuple] = {}

    def record(key: tuple, *a: Any) -> None:
        by_key[key] = a  # a replay overwrites

    core = FusionCore(config, recorder=record)
    for ev in sorted(events, key=lambda e: e[1]):
        if ev[0] == "imu":
            core.add_imu(ev[1], ev[2], ev[3])
        else:
            core.add_measurement(*ev)
    core.finalise()
    if not by_key:
        raise FusionError("the filter never initialised: no GNSS fix in the events")
    rec = [by_key[k] for k in sorted(by_key)]
    n = len(rec)
    xf = np.array([r[5] for r in rec])
    pf = np.array([r[6] for r in rec])
    xs, ps = xf.copy(), pf.copy()
    for k in range(n - 2, -1, -1):
        _, _, x_pred, p_pred, f, _, _ = rec[k + 1]
        c = np.linalg.solve(p_pred, f @ pf[k]).T  # P_filt F^T P_pred^-1 (both P symmetric)
        dx = xs[k + 1] - x_pred
        dx[TH] = wrap(dx[TH])
        xk = xf[k] + c @ dx
        xk[TH] = wrap(xk[TH])
        xs[k] = xk
        pk = pf[k] + c @ (ps[k + 1] - p_pred) @ c.T
        ps[k] = 0.5 * (pk + pk.T)
    return Smoothed(np.array([r[0] for r in rec], dtype=np.int64), [r[1] for r in rec], xs, ps, xf, pf)
