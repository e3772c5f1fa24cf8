"""The FusionCore's types (configuration, estimate, history snapshot, event) and the checks of its public,
validating input path (stamps, z, R as the caller gives them)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from services.estimator.ekf import GatingConfig
from services.estimator.ekf_model import InitialSigmas, ProcessNoise, SensorMount

IMU = "imu"


class FusionError(ValueError):
    """Malformed input (unknown kind, wrong shape, non-integer stamp) or a query the core cannot answer."""


@dataclass(frozen=True)
class FusionConfig:
    """The filter's configuration; what EstimatorSettings sets has no default here (settings.fusion_config())."""

    noise: ProcessNoise
    gating: GatingConfig
    gyro_bias: bool
    gnss_bias: bool  # the GNSS position bias common to both antennas (sigma, tau in noise)
    gyro_sigma: float  # rad/s, per IMU sample: R of the yaw-rate measurement
    # the gyro's scale-factor error: R grows by gyro_scale_var * r^2 (EstimatorSettings.gyro_scale_std)
    gyro_scale_var: float
    window_s: float
    max_future_s: float
    initial: InitialSigmas = field(default_factory=InitialSigmas)
    imu_name: str = IMU
    init_heading_max_age_s: float = 0.2
    max_predict_dt_s: float = 0.01
    # the yaw-rate noise is added per gyro interval; with no gyro sample for this long, at other events too
    yaw_noise_max_s: float = 0.01


class Estimate(NamedTuple):  # a NamedTuple: built at every output tick, several times cheaper than a dataclass
    """x, P at stamp_ns; newest_ns: stamp of the newest event it includes; accel: the held IMU input."""

    stamp_ns: int
    x: np.ndarray
    P: np.ndarray
    newest_ns: int = -1
    accel: tuple[float, float] = (0.0, 0.0)


class Snapshot(NamedTuple):
    """The filter after one event of the history (what a rewind restores); built by FusionCore._snapshot only."""

    t: int | None
    x: np.ndarray
    P: np.ndarray
    rejections: dict[str, int]
    accel: tuple[float, float]
    init: bool
    pre_heading: tuple[int, float] | None
    last_gyro: float
    yaw_t: int


# recorder(order_key, stamp_ns, kind, x_pred, P_pred, F, x_filt, P_filt), per processed event after
# initialisation; a replay after a late event calls it again for the same keys (the last call counts)
Recorder = Callable[[tuple, int, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], None]
# on_final(stamp_ns, kind, x, P): an event left the history window, its posterior is final
FinalHook = Callable[[int, str, np.ndarray, np.ndarray], None]


class Event:
    __slots__ = ("key", "kind", "mount", "outcome", "r", "stamp", "z")

    def __init__(self, key: tuple, kind: str, stamp: int, z: np.ndarray, r: Any, mount: SensorMount) -> None:
        self.key, self.kind, self.stamp, self.z, self.r, self.mount = key, kind, stamp, z, r, mount
        self.outcome: str | None = None


new_snapshot = tuple.__new__  # Snapshot from a tuple without NamedTuple.__new__'s argument handling: per event


def stamp_of(stamp_ns: Any) -> int:
    if type(stamp_ns) is int:
        return stamp_ns
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int | np.integer):
        raise FusionError(f"stamps are integer nanoseconds, got {type(stamp_ns).__name__}")
    return int(stamp_ns)


def vector(v: Any, dim: int, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError) as e:
        raise FusionError(f"{what} is not numeric: {v!r}") from e
    if a.shape != (dim,):
        raise FusionError(f"{what} needs {dim} values, got shape {np.shape(v)}")
    return a


def covariance(r: Any, dim: int) -> np.ndarray:
    try:
        a = np.asarray(r, dtype=float)
    except (TypeError, ValueError) as e:
        raise FusionError(f"R is not numeric: {r!r}") from e
    if a.ndim == 0:
        return np.eye(dim) * float(a)
    if a.shape == (dim,):
        return np.diag(a)
    if a.shape != (dim, dim):
        raise FusionError(f"R needs shape ({dim},{dim}), ({dim},) or a scalar, got {a.shape}")
    return a if dim == 1 else 0.5 * (a + a.T)
