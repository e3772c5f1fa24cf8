"""Asynchronous, time-ordered sensor fusion around the EKF, with rewind for late measurements.

Events arrive in any order and are applied in measurement-time order, each at its own stamp (nothing is
resampled). The IMU is the process input (its acceleration is held from one sample to the next) and its
gyro z is the yaw-rate measurement (eq. 4.23). A snapshot after every event over a history window lets a
late event be applied at its true time: rewind to the snapshot before it and re-apply everything after.

Processing is lazy: admitted events are queued in order and run when a result is asked for (estimate,
state_at, counters) or when the history needs pruning, so a burst of late events costs one replay. The
order is a total order on event content (stamp, kind, sensor, values), so any arrival order within the
window gives bit-identical results.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from services.common.angles import wrap
from services.estimator.ekf import Ekf
from services.estimator.ekf_model import (
    MEAS_DIM,
    PX,
    PY,
    RANK,
    TH,
    YR,
    SensorMount,
)
from services.estimator.fusion_types import (
    IMU,
    Estimate,
    Event,
    FinalHook,
    FusionConfig,
    FusionError,
    Recorder,
    Snapshot,
    covariance,
    new_snapshot,
    stamp_of,
    vector,
)

__all__ = ["Estimate", "FusionConfig", "FusionCore", "FusionError", "Snapshot"]

NS = 1_000_000_000
OUTCOMES = ("accepted", "readmitted", "gated", "pre_init")
REJECTIONS = ("late_rejected", "duplicates", "invalid", "future_rejected")


class FusionCore:
    """Time-ordered EKF fusion of IMU, GNSS antennas, dual-antenna heading, Correvit, yaw rate, wheels."""

    def __init__(
        self,
        config: FusionConfig,
        on_final: FinalHook | None = None,
        recorder: Recorder | None = None,
    ) -> None:
        self.config = cfg = config
        if cfg.window_s <= 0 or cfg.max_future_s <= 0:
            raise FusionError("window_s and max_future_s must be positive")
        self._ekf = Ekf(cfg.noise, cfg.gating, cfg.gyro_bias, cfg.max_predict_dt_s, cfg.gnss_bias)
        self._window_ns = int(cfg.window_s * NS)
        self._future_ns = int(cfg.max_future_s * NS)
        self._prune_ns = 2 * self._window_ns  # the history is pruned (to one window) past two windows
        self._init_age_ns = int(cfg.init_heading_max_age_s * NS)
        self._yaw_gap_ns = int(cfg.yaw_noise_max_s * NS)
        self._gyro_var = cfg.gyro_sigma**2
        self._gyro_scale_var = cfg.gyro_scale_var
        self._imu_mount = SensorMount(cfg.imu_name)
        self._on_final = on_final
        self._recorder = recorder
        # filter state that snapshots capture
        self._t: int | None = None
        self._accel: tuple[float, float] = (0.0, 0.0)
        self._init = False
        self._pre_heading: tuple[int, float] | None = None
        self._last_gyro = 0.0
        self._yaw_t = 0  # stamp up to which the yaw-rate noise is in P
        # history
        self._keys: list[tuple] = []
        self._events: list[Event] = []
        self._snaps: list[Snapshot] = []
        self._keyset: set[tuple] = set()
        self._base = self._snapshot()
        self._newest: int | None = None
        self._floor = -1  # events at or before this stamp are late: the history starts after it (seed, _set_base)
        self._counts: dict[str, dict[str, int]] = {}
        self._last_stamp: dict[str, int] = {}
        self._last_outcome: dict[str, tuple[int, str]] = {}
        self._last_fused: dict[str, int] = {}
        self.last_rejection: str | None = None  # why the last add_* returned False

    # ------------------------------------------------------------ input

    def add_imu(self, stamp_ns: int, accel_xy: Sequence[float], gyro_z: float) -> bool:
        """IMU sample (specific force body x/y in m/s^2, gyro z in rad/s). True when admitted."""
        try:
            ax, ay = accel_xy
            z = (float(ax), float(ay), float(gyro_z))
        except (TypeError, ValueError) as e:
            raise FusionError(f"IMU sample needs 2 accel values and a gyro value: {accel_xy!r}, {gyro_z!r}") from e
        return self._admit(IMU, stamp_of(stamp_ns), z, z, None, self._imu_mount)

    def add_measurement(
        self,
        kind: str,
        stamp_ns: int,
        z: Sequence[float] | float,
        R: Any,
        sensor_params: SensorMount | Mapping[str, Any] | None = None,
    ) -> bool:
        """Measurement of `kind` (gnss, heading, correvit, wheel, yaw_rate); R: m x m covariance, or a
        vector of variances, or one variance. True when admitted to the history (gating happens later)."""
        dim = MEAS_DIM.get(kind)
        if dim is None:
            raise FusionError(f"unknown measurement kind {kind!r}; known: {sorted(MEAS_DIM)}")
        zv = vector(z, dim, "z")
        r = covariance(R, dim)
        mount = SensorMount.coerce(sensor_params, kind)
        if kind == "wheel" and mount.radius <= 0.0:
            raise FusionError(f"wheel {mount.name!r} needs a positive radius")
        stamp = stamp_of(stamp_ns)
        rl = r.ravel().tolist()
        if not (all(map(math.isfinite, rl)) and all(v > 0.0 for v in rl[:: dim + 1])):
            self._reject(kind, "invalid")
            return False
        return self._admit(kind, stamp, tuple(zv.tolist()), zv, r, mount)

    def add_validated(self, kind: str, stamp: int, z: tuple, r: np.ndarray | None, mount: SensorMount) -> bool:
        """The admission path of a caller that has validated already (EstimatorCore): stamp an int, z a tuple
        of finite floats of the kind's size ((ax, ay, gyro_z) for IMU), r a finite m x m covariance with a
        positive diagonal (None for IMU), no event given twice and none in the far future (EstimatorCore's
        reorder.py checks both; they are not looked for here, so do not mix with add_imu / add_measurement on
        one core). Only the history's own bound remains (_insert). True when admitted."""
        zv = z if kind == IMU else np.array(z)
        return self._insert(kind, stamp, (stamp, RANK[kind], mount.name, *z, mount.angle), zv, r, mount)

    def _admit(self, kind: str, stamp: int, zl: tuple, z: Any, r: Any, mount: SensorMount) -> bool:
        if not all(map(math.isfinite, zl)):
            self._reject(kind, "invalid")
            return False
        key = (stamp, RANK[kind], mount.name, *zl, mount.angle)
        if key in self._keyset:
            self._reject(kind, "duplicates")
            return False
        if self._newest is not None and stamp > self._newest + self._future_ns:
            self._reject(kind, "future_rejected")
            return False
        if not self._insert(kind, stamp, key, z, r, mount):
            return False
        self._keyset.add(key)
        return True

    def _insert(self, kind: str, stamp: int, key: tuple, z: Any, r: Any, mount: SensorMount) -> bool:
        """The event goes into the history at its place in the total order, unless it is older than what the
        history can rewind to (before the window, or at or before a seed): such an event is counted
        `late_rejected`, never predicted to (a negative dt)."""
        newest = self._newest
        if stamp <= self._floor or (newest is not None and stamp < newest - self._window_ns):
            self._reject(kind, "late_rejected")
            return False
        self.last_rejection = None
        ev = Event(key, kind, stamp, z, r, mount)
        keys = self._keys
        if not keys or key > keys[-1]:
            keys.append(key)
            self._events.append(ev)
        else:
            i = bisect_right(keys, key)
            keys.insert(i, key)
            self._events.insert(i, ev)
            del self._snaps[i:]  # everything from i on is replayed
        if newest is None or stamp > newest:
            self._newest = newest = stamp
        last = self._last_stamp
        name = mount.name
        if name not in last or stamp > last[name]:
            last[name] = stamp
        if keys[0][0] < newest - self._prune_ns:
            self._prune()
        return True

    # ------------------------------------------------------------ processing

    def process_pending(self) -> None:
        """Run every queued event (in order, from the snapshot before the first one)."""
        events, snaps = self._events, self._snaps
        i = len(snaps)  # snapshots exist for the processed prefix only
        n = len(events)
        if i >= n:
            return
        self._restore(snaps[i - 1] if i > 0 else self._base)
        last_outcome, last_fused = self._last_outcome, self._last_fused
        process, snapshot, counts = self._process, self._snapshot, self._counts
        for ev in events[i:]:
            outcome = process(ev)
            if outcome != ev.outcome:
                c = counts.get(ev.kind) or self._kind_counts(ev.kind)
                if ev.outcome is not None:
                    c[ev.outcome] -= 1
                c[outcome] += 1
                ev.outcome = outcome
            snaps.append(snapshot())
            if ev.kind == IMU:
                continue
            name = ev.mount.name
            prev = last_outcome.get(name)
            if prev is None or ev.stamp >= prev[0]:
                last_outcome[name] = (ev.stamp, outcome)
            if (outcome == "accepted" or outcome == "readmitted") and ev.stamp > last_fused.get(name, -1):
                last_fused[name] = ev.stamp

    def _process(self, ev: Event) -> str:
        kind = ev.kind
        if not self._init:
            return self._process_pre_init(ev)
        ekf = self._ekf
        rec = self._recorder
        stamp = ev.stamp
        dt = (stamp - self._t) / NS
        yaw_dt = 0.0  # the yaw-rate noise of the gyro interval that ends here (ekf_model docstring)
        if kind == IMU or stamp - self._yaw_t > self._yaw_gap_ns:
            yaw_dt = (stamp - self._yaw_t) / NS
            self._yaw_t = stamp
        ekf.predict(dt, self._accel, rec is not None, yaw_dt)
        self._t = stamp
        if rec is not None:
            x_pred, p_pred = ekf.x, ekf.P
        if kind == IMU:
            z = ev.z
            self._accel = (z[0], z[1])
            self._last_gyro = z[2]
            res = ekf.update_yaw_rate(z[2], self._gyro_var + self._gyro_scale_var * z[2] * z[2], self._imu_mount)
        else:
            res = ekf.update(kind, ev.z, ev.r, ev.mount)
        if rec is not None:
            rec(ev.key, ev.stamp, kind, x_pred, p_pred, ekf.last_f, ekf.x, ekf.P)
        if res.accepted:
            return "readmitted" if res.readmitted else "accepted"
        return "gated"

    def _process_pre_init(self, ev: Event) -> str:
        kind = ev.kind
        if kind == IMU:
            self._t = ev.stamp
            self._accel = (ev.z[0], ev.z[1])
            self._last_gyro = ev.z[2]
        elif kind == "heading":
            self._pre_heading = (ev.stamp, wrap(ev.z[0] - ev.mount.angle))
        elif kind == "gnss":
            self._initialise(ev)
            return "accepted"
        return "pre_init"

    def _initialise(self, ev: Event) -> None:
        """Start at the first GNSS fix, with the latest heading when one is recent enough (eq. 4.19)."""
        sig = self.config.initial
        ph = self._pre_heading
        known = ph is not None and ev.stamp - ph[0] <= self._init_age_ns
        theta = ph[1] if known else 0.0
        dim = self._ekf.dim
        x = np.zeros(dim)
        c, s = math.cos(theta), math.sin(theta)
        sx, sy = ev.mount.p
        x[PX] = ev.z[0] - (c * sx - s * sy)
        x[PY] = ev.z[1] - (s * sx + c * sy)
        x[TH] = theta
        x[YR] = self._last_gyro
        sb = self.config.noise.gnss_bias_sigma
        p0 = sig.covariance(dim, heading_known=known, gnss_bias=sb)
        p0[PX, PX] += ev.r[0, 0]
        p0[PY, PY] += ev.r[1, 1]
        gb = self._ekf.layout.gb
        if gb >= 0:  # p = z - lever - b with b unknown: p's error is b's error with the opposite sign
            for i in (PX, PY):
                p0[i, i] += sb * sb
                p0[i, gb + i] = p0[gb + i, i] = -sb * sb
        if not known:  # the lever arm's direction is unknown too
            p0[PX, PX] += sx * sx + sy * sy
            p0[PY, PY] += sx * sx + sy * sy
        self._ekf.reset(x, p0)
        self._t = self._yaw_t = ev.stamp
        self._init = True
        if self._recorder is not None:
            e = self._ekf
            self._recorder(ev.key, ev.stamp, ev.kind, e.x, e.P, np.eye(dim), e.x, e.P)

    def seed(self, stamp_ns: int, x: Sequence[float], P: np.ndarray, accel: tuple[float, float]) -> None:
        """Start from a known estimate instead of the first GNSS fix (a restarted estimator's last published
        state or filter snapshot): x, P of every state (state_names) at stamp_ns, or of the 6 planar states only,
        the others (gyro bias, GNSS bias) then from their priors, uncorrelated. Only before any event; later
        events at or before stamp_ns are late."""
        if self._events or self._init:
            raise FusionError("seed() needs a fresh core")
        dim = self._ekf.dim
        n = len(x)
        if n not in (6, dim) or np.shape(P) != (n, n):
            raise FusionError(f"seed() needs x of 6 or {dim} states and P to match, got {n} and {np.shape(P)}")
        x0 = np.zeros(dim)
        x0[:n] = x
        p0 = self.config.initial.covariance(dim, heading_known=True, gnss_bias=self.config.noise.gnss_bias_sigma)
        p0[:n, :n] = P
        self._ekf.reset(x0, p0)
        stamp = stamp_of(stamp_ns)
        self._t = self._yaw_t = self._floor = stamp
        self._accel = (float(accel[0]), float(accel[1]))
        self._last_gyro = float(x0[YR])
        self._init = True
        self._base = self._snapshot()

    def _snapshot(self) -> Snapshot:
        e = self._ekf
        return new_snapshot(Snapshot, (self._t, e.x, e.P, e.rejections, self._accel, self._init,
                                        self._pre_heading, self._last_gyro, self._yaw_t))

    def _restore(self, snap: Snapshot) -> None:
        e = self._ekf
        (self._t, e.x, e.P, e.rejections, self._accel, self._init, self._pre_heading, self._last_gyro,
         self._yaw_t) = snap

    def _set_base(self, snap: Snapshot, stamp: int) -> None:
        """The history now starts after the event at `stamp` (its posterior `snap`): nothing at or before it can
        be applied any more (it would be predicted to backwards), so it is late (_insert). The window check
        already refuses such events after a prune; after finalise() the floor is what refuses them."""
        self._base = snap
        self._floor = max(self._floor, stamp)

    def _prune(self) -> None:
        """Finalise and drop events older than the window (the last dropped one becomes the base)."""
        self.process_pending()
        assert self._newest is not None
        j = bisect_left(self._keys, (self._newest - self._window_ns,))
        if j == 0:
            return
        if self._on_final is not None:
            for ev, snap in zip(self._events[:j], self._snaps[:j], strict=True):
                if snap.init:
                    self._on_final(ev.stamp, ev.kind, snap.x, snap.P)
        self._set_base(self._snaps[j - 1], self._events[j - 1].stamp)
        for k in self._keys[:j]:
            self._keyset.discard(k)
        del self._keys[:j], self._events[:j], self._snaps[:j]

    def finalise(self) -> None:
        """Process and hand every remaining event to on_final (end of an offline run)."""
        self.process_pending()
        if self._on_final is not None:
            for ev, snap in zip(self._events, self._snaps, strict=True):
                if snap.init:
                    self._on_final(ev.stamp, ev.kind, snap.x, snap.P)
        if self._snaps:
            self._set_base(self._snaps[-1], self._events[-1].stamp)
        self._keyset.clear()
        self._keys.clear()
        self._events.clear()
        self._snaps.clear()

    # ------------------------------------------------------------ output

    @property
    def state_names(self) -> tuple[str, ...]:
        """The states of x and P in order (ekf_model.StateLayout.names)."""
        return self._ekf.layout.names

    @property
    def initialised(self) -> bool:
        self.process_pending()
        return self._init

    def estimate(self) -> Estimate:
        """Posterior after the newest event: (stamp, x, P)."""
        self.process_pending()
        if not self._init or self._t is None:
            raise FusionError("the filter is not initialised yet (waiting for a GNSS fix)")
        return Estimate(self._t, self._ekf.x.copy(), self._ekf.P.copy(), self._t, self._accel)

    def state_at(self, stamp_ns: int) -> Estimate:
        """The estimate predicted to stamp_ns (from the last event at or before it), filter unchanged."""
        self.process_pending()
        stamp = stamp_of(stamp_ns)
        ekf = self._ekf
        t = self._t
        if t is not None and stamp >= t:  # the usual case: from the newest event
            x, p, accel, init, yaw_t = ekf.x, ekf.P, self._accel, self._init, self._yaw_t
        else:
            i = bisect_right(self._keys, (stamp, math.inf))
            snap = self._snaps[i - 1] if i > 0 else self._base
            t, x, p, accel, init, yaw_t = snap.t, snap.x, snap.P, snap.accel, snap.init, snap.yaw_t
        if not init or t is None or stamp < t:
            raise FusionError(f"no estimate at {stamp} (not initialised or older than the history)")
        saved = ekf.x, ekf.P
        try:
            ekf.x, ekf.P = x, p
            ekf.predict((stamp - t) / NS, accel, yaw_noise_s=(stamp - yaw_t) / NS)
            return Estimate(stamp, ekf.x, ekf.P, t, accel)
        finally:
            ekf.x, ekf.P = saved

    def counters(self) -> dict[str, dict[str, int]]:
        """Per kind: accepted, readmitted, gated, pre_init, late_rejected, duplicates, invalid, future_rejected."""
        self.process_pending()
        return {k: dict(v) for k, v in self._counts.items()}

    def last_outcomes(self) -> dict[str, tuple[int, str]]:
        """Per sensor name: (stamp, outcome) of its newest processed event (accepted, gated, ...)."""
        self.process_pending()
        return self._last_outcome

    def last_fused(self) -> dict[str, int]:
        """Per sensor name: the newest stamp whose measurement was accepted (or re-admitted)."""
        self.process_pending()
        return self._last_fused

    def last_stamps(self) -> dict[str, int]:
        """Newest admitted stamp per sensor name."""
        return dict(self._last_stamp)

    def stale_sensors(self, now_ns: int, timeouts: Mapping[str, float]) -> list[str]:
        """Sensors (by name) whose newest admitted stamp is older than their timeout (s), or never seen."""
        now = stamp_of(now_ns)
        out = []
        for name, timeout in timeouts.items():
            last = self._last_stamp.get(name)
            if last is None or now - last > timeout * NS:
                out.append(name)
        return sorted(out)

    def _reject(self, kind: str, what: str) -> None:
        self.last_rejection = what
        self._kind_counts(kind)[what] += 1

    def _kind_counts(self, kind: str) -> dict[str, int]:
        c = self._counts.get(kind)
        if c is None:
            c = self._counts[kind] = dict.fromkeys(OUTCOMES + REJECTIONS, 0)
        return c
