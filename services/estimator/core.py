"""The estimator service's pure core: schema messages in, FusionCore events in measurement-time order,
VehicleState out at a fixed rate on the measurement-time line.

Three layers: reorder.py admits and releases the inputs in measurement-time order (the one place that checks
future, late and duplicate stamps), measurements.py maps each released input to filter measurements (kind, z,
R, mounting), FusionCore (fusion.py) runs them through the EKF with a rewindable history. Output tick T (a
multiple of the output period on the GPS time line) is published when the release horizon passes T, as
state_at(T): it holds every released measurement with stamp <= T. Offline (`harness.drive`, inputs sorted by
stamp) the outputs do not depend on the file order.

Restart: STATE is latched (services/runtime/latch.py), so a restarted estimator receives the last state it
published before any measurement. It starts from that (FusionCore.seed) instead of re-initialising from the next
fix, when the first measurement is at most WARM_MAX_GAP_S after it: position and heading carry on (no jump to a
single fix, the GNSS bias learned anew against the kept position), velocity and yaw rate too, with the covariance
of an unknown acceleration (WARM_ACCEL_STD, WARM_YAW_ACCEL_STD) over the gap; counted `warm_restart`.
The bias states are not in STATE: the core also publishes the whole filter (FilterSnapshot on ESTIMATOR_FILTER,
every `snapshot_period_s` on the output ticks, the first at the first initialised tick; latched too). With a
snapshot of its own state layout the restart keeps the biases and their covariance (`warm_restart_full` as well):
the planar states from the newer STATE when there is one, the biases with the snapshot's regression on them
(b's error = K e + c, K = P_bm P_mm^-1: the joint stays a covariance), the gap inflated as above. A snapshot of
another layout, a malformed one or one too old is refused (`rejected.filter_snapshot.*`) and the restart falls
back to STATE alone. A STATE or snapshot that arrives after the first measurement (any recording run offline)
is ignored.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from schemas import Message, keys
from schemas.codec import Header
from schemas.enums import StateFlags
from schemas.messages import (
    FROZEN_MAP_FRAME,
    EnuReference,
    FilterSnapshot,
    GnssFix,
    Heading,
    Imu,
    LidarOdometry,
    OpticalVelocity,
    Pose2D,
    SteeringAngle,
    VehicleState,
    WheelSpeeds,
)
from services.estimator.ekf_model import SensorMount
from services.estimator.fusion import Estimate, FusionCore, FusionError
from services.estimator.measurements import INPUTS as MEASURED
from services.estimator.measurements import Measurements, valid_r
from services.estimator.reorder import Reorder
from services.estimator.settings import EstimatorSettings, Geometry
from services.runtime.core import Output, ServiceCore

NS = 1_000_000_000
WARM_MAX_GAP_S = 2.0  # a restart's last state older than this at the first measurement: re-initialise instead
WARM_ACCEL_STD = 5.0  # m/s^2: how much the car's acceleration may have changed while the estimator was down
WARM_YAW_ACCEL_STD = 0.5  # rad/s^2, likewise its yaw acceleration
INPUTS = ("imu", "enu_ref", *MEASURED[1:])  # the inputs counted `in.NAME` (eval's rows)
IN_KEYS = {name: f"in.{name}" for name in INPUTS}
TIMEOUT_FLAGS = {
    "imu": StateFlags.IMU_TIMEOUT,
    "gnss1": StateFlags.GNSS1_TIMEOUT,
    "gnss2": StateFlags.GNSS2_TIMEOUT,
    "heading": StateFlags.HEADING_TIMEOUT,
    "correvit": StateFlags.CORREVIT_TIMEOUT,
    "wheels": StateFlags.WHEELS_TIMEOUT,
}
STATE_KEY = keys.STATE.key()
FILTER_KEY = keys.ESTIMATOR_FILTER.key()
UNINIT_COV = 1e6  # variance published before initialisation
# plain ints: IntFlag arithmetic costs an enum construction per operation, per output tick
DEAD_RECKONING, GNSS_OUTLIER, WHEEL_SLIP, NOT_INITIALISED = (
    int(f) for f in (StateFlags.DEAD_RECKONING, StateFlags.GNSS_OUTLIER, StateFlags.WHEEL_SLIP,
                     StateFlags.NOT_INITIALISED))


class EstimatorCore(ServiceCore):
    """IMU, GNSS 1/2, heading, Correvit, wheels + steering (+ kiss-icp's odometry and SLAM's pose when
    settings.inputs says so) -> fsd/state (VehicleState)."""

    name = "estimator"

    def __init__(self, settings: EstimatorSettings | None = None, geometry: Geometry | None = None,
                 event_log: list | None = None) -> None:
        super().__init__()
        self.settings = st = settings or EstimatorSettings()
        self.geometry = geometry or Geometry()
        if (st.output_rate_hz <= 0 or st.history_s <= 0 or st.output_delay_s < 0 or st.snapshot_period_s < 0
                or not 0 <= st.imu_wait_s < st.history_s):
            raise ValueError("estimator: output_rate_hz and history_s must be positive, output_delay_s and "
                             "snapshot_period_s >= 0, imu_wait_s in [0, history_s)")
        self.event_log = event_log  # every event handed to the FusionCore, for the offline smoother
        self._period = round(NS / st.output_rate_hz)
        self._delay = round(st.output_delay_s * NS)
        self._history = round(st.history_s * NS)
        self._future = round(st.max_future_s * NS)
        self._timeouts = {k: round(v * NS) for k, v in st.timeouts_s.items()}
        self._timeout_list = tuple((name, int(flag), self._timeouts.get(name, NS))
                                   for name, flag in TIMEOUT_FLAGS.items())
        self._dr_ns = round(st.dead_reckoning_s * NS)
        self._snap_period = round(st.snapshot_period_s * NS)
        self._dispatch: dict[str, object] = {}
        self._reset()
        self.on(keys.IMU, self._on_imu)
        self.on(keys.GNSS_FIX, self._on_gnss)
        self.on(keys.HEADING, self._on_heading)
        self.on(keys.CORREVIT, self._on_correvit)
        self.on(keys.WHEELS, self._on_wheels)
        self.on(keys.STEERING, self._on_steering)
        self.on(keys.ENU_REF, self._on_enu_ref)
        self.on(keys.STATE, self._on_own_state)
        self.on(keys.ESTIMATOR_FILTER, self._on_own_filter)
        if st.inputs.lidar_odometry:  # unsubscribed when off: the run is today's to the bit
            self.on(keys.LIDAR_ODOMETRY, self._on_lidar_odometry)
        if st.inputs.slam_pose:
            self.on(keys.SLAM_POSE, self._on_slam_pose)
        self._states_text = ",".join(self.fusion.state_names)

    def _reset(self) -> None:
        self.fusion = FusionCore(self.settings.fusion_config())
        self._order = Reorder(self._delay, self._history, self._future, self.counts,
                              process_wait_ns=round(self.settings.imu_wait_s * NS))
        self._measure = Measurements(self.settings, self.geometry, self.fusion.config.imu_name, self.counts,
                                     self._state_at, self._gnss_lost)
        self._next_tick: int | None = None
        self._last_in: dict[str, int] = {}
        self._reject_run = 0
        self.enu_ref: EnuReference | None = None
        self._warm: VehicleState | None = None  # a restart's last published state, until the first release
        self._warm_filter: FilterSnapshot | None = None  # and its last filter snapshot
        self._next_snap: int | None = None  # the next snapshot's tick (None: the first initialised one)

    def handle(self, key: str, msg: Message) -> Sequence[Output]:
        """As ServiceCore.handle, with the key -> handler match cached (a dict lookup per message)."""
        h = self._dispatch.get(key)
        if h is None:
            h = self.handler_for(key)
            if h is None:
                self.counts["unhandled"] += 1
                return ()
            self._dispatch[key] = h
        return h(key, msg)

    # ------------------------------------------------------------ inputs

    def _on_imu(self, key: str, m: Message) -> Sequence[Output]:
        assert isinstance(m, Imu)
        ax, ay, _ = m.accel.tolist()
        v = (ax, ay, m.gyro.tolist()[2])
        return self._arrive("imu", m.header.stamp, v, v)

    def _on_gnss(self, key: str, m: Message) -> Sequence[Output]:
        assert isinstance(m, GnssFix)
        if m.antenna not in (1, 2):
            self.reject("gnss_antenna", f"antenna {m.antenna} on {key}")
            return ()
        name = f"gnss{m.antenna}"
        if int(m.fix) < self.settings.gnss_min_fix:
            self.reject(f"{name}.no_fix", f"fix type {int(m.fix)}")
            return ()
        e, n = float(m.enu[0]), float(m.enu[1])
        if not (math.isfinite(e) and math.isfinite(n)):
            self.reject(f"{name}.no_enu", "enu is NaN (no p_ref yet)")
            return ()
        sd = m.pos_std
        return self._arrive(name, m.header.stamp, (e, n, float(sd[0]), float(sd[1])), (e, n))

    def _on_heading(self, key: str, m: Message) -> Sequence[Output]:
        assert isinstance(m, Heading)
        v = (m.heading, m.std)
        return self._arrive("heading", m.header.stamp, v, v)

    def _on_correvit(self, key: str, m: Message) -> Sequence[Output]:
        assert isinstance(m, OpticalVelocity)
        v = (m.vx, m.vy)
        return self._arrive("correvit", m.header.stamp, v, v)

    def _on_wheels(self, key: str, m: Message) -> Sequence[Output]:
        assert isinstance(m, WheelSpeeds)
        v = tuple(m.omega.tolist())
        return self._arrive("wheels", m.header.stamp, v, v)

    def _on_steering(self, key: str, m: Message) -> Sequence[Output]:
        assert isinstance(m, SteeringAngle)
        return self._arrive("steering", m.header.stamp, (m.angle,), (m.angle,))

    def _on_lidar_odometry(self, key: str, m: Message) -> Sequence[Output]:
        """kiss-icp's step from stamp_from to header.stamp: a velocity at the midpoint (measurements.py)."""
        assert isinstance(m, LidarOdometry)
        t0, t1 = m.stamp_from, m.header.stamp
        v = (*m.delta.tolist(), *m.cov.ravel().tolist(), (t1 - t0) / NS)
        return self._arrive("lidar_odometry", (t0 + t1) // 2, v, v)

    def _on_slam_pose(self, key: str, m: Message) -> Sequence[Output]:
        """SLAM's pose: only on a frozen map (header.frame), fused while GNSS is lost (map_frame.py)."""
        assert isinstance(m, Pose2D)
        if m.header.frame != FROZEN_MAP_FRAME:
            self.counts["slam_pose_mapping"] += 1  # not an error: SLAM is still making its map
            return ()
        v = (*m.pose.tolist(), *m.cov.ravel().tolist())
        return self._arrive("slam_pose", m.header.stamp, v, v)

    def _state_at(self, stamp: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The filter's (x, P) at a released stamp (None before initialisation or before its history)."""
        f = self.fusion
        if not f.initialised:
            return None
        try:
            est = f.state_at(stamp)
        except FusionError:
            return None
        return est.x, est.P

    def _gnss_lost(self, stamp: int) -> bool:
        """No GNSS fix fused within dead_reckoning_s before `stamp` (the DEAD_RECKONING flag's rule)."""
        fused = self.fusion.last_fused()
        newest = max(fused.get("gnss1", -1), fused.get("gnss2", -1))
        return newest < 0 or stamp - newest > self._dr_ns

    def _on_own_state(self, key: str, m: Message) -> Sequence[Output]:
        """The latched last state of this estimator's previous process: kept for a warm restart (module doc)."""
        assert isinstance(m, VehicleState)
        if self._order.newest is None and not m.flags & NOT_INITIALISED and not self.fusion.initialised:
            self._warm = m
        return ()

    def _on_own_filter(self, key: str, m: Message) -> Sequence[Output]:
        """The latched last filter snapshot of this estimator's previous process: kept for a warm restart when it
        is of this filter's state layout and well formed (module doc)."""
        assert isinstance(m, FilterSnapshot)
        if self._order.newest is not None or self.fusion.initialised:
            return ()
        problem = self._snapshot_problem(m)
        if problem is not None:
            self.reject(f"filter_snapshot.{problem[0]}", problem[1])
            return ()
        self._warm_filter = m
        return ()

    def _snapshot_problem(self, m: FilterSnapshot) -> tuple[str, str] | None:
        """(reason, detail) when the snapshot cannot seed this filter, else None."""
        if m.states != self._states_text:
            return "layout", f"states {m.states!r}, this filter's {self._states_text!r}"
        n = len(self.fusion.state_names)
        if m.x.shape != (n,) or m.cov.shape != (n, n):
            return "shape", f"x {m.x.shape}, cov {m.cov.shape} for {n} states"
        try:
            np.linalg.cholesky(0.5 * (m.cov + m.cov.T))
        except np.linalg.LinAlgError:
            return "covariance", "not positive definite"
        return None

    def _warm_start(self, first: int) -> None:
        """Seed the filter from the kept snapshot and state (or the state alone) when the first measurement
        (stamp `first`) is not too far after them."""
        state, snap = self._warm, self._warm_filter
        self._warm = self._warm_filter = None
        if snap is not None:
            stamp, x, p, accel = _carried(snap, state)
        elif state is not None:
            stamp, x, p, accel = state.header.stamp, state.x, np.array(state.cov, dtype=float), state.accel
        else:
            return
        gap = (first - stamp) / NS
        if not 0.0 < gap <= WARM_MAX_GAP_S:
            self.counts["warm_restart_too_old"] += 1
            return
        # an acceleration error a over the gap g moves the position by a g^2 / 2: the same as a velocity error of
        # a g / 2 at the seed, which the prediction over the gap carries into the position and heading
        dv, dr = WARM_ACCEL_STD * gap / 2, WARM_YAW_ACCEL_STD * gap / 2
        p[3, 3] += dv * dv
        p[4, 4] += dv * dv
        p[5, 5] += dr * dr
        self.fusion.seed(stamp, x, p, (float(accel[0]), float(accel[1])))
        self.counts["warm_restart"] += 1
        if snap is not None:
            self.counts["warm_restart_full"] += 1

    def _on_enu_ref(self, key: str, m: Message) -> Sequence[Output]:
        assert isinstance(m, EnuReference)
        old = self.enu_ref
        self.enu_ref = m
        if old is not None and float(np.max(np.abs(old.ecef - m.ecef))) > 1e-3:
            # a new origin: positions in the history are in the old frame; start again
            self.counts["enu_ref_changed"] += 1
            counts = self.counts
            self._reset()
            self.enu_ref, self.counts = m, counts
        return ()

    # ------------------------------------------------------------ ordering

    def _arrive(self, name: str, stamp: int, values: tuple, check: tuple) -> Sequence[Output]:
        self.counts[IN_KEYS[name]] += 1
        if not all(map(math.isfinite, check)):
            self.reject(f"{name}.nan", "non-finite value")
            return ()
        order = self._order
        why = order.check(name, stamp)
        if why is not None:
            if why == "duplicate":
                self.reject(f"{name}.duplicate", f"stamp {stamp}")
                return ()
            return self._time_reject(name, why, stamp)
        self._reject_run = 0
        return order.offer(name, stamp, values, self._release, self._publish_until)

    def _time_reject(self, name: str, reason: str, stamp: int) -> Sequence[Output]:
        self.reject(f"{name}.{reason}", f"stamp {stamp} vs newest {self._order.newest}")
        self._reject_run += 1
        if self._reject_run >= self.settings.reset_after_rejections:
            self.counts["time_jump_resets"] += 1
            counts, ref = self.counts, self.enu_ref
            self._reset()
            self.counts, self.enu_ref = counts, ref
        return ()

    # ------------------------------------------------------------ release (measurement-time order)

    def _release(self, item: tuple) -> None:
        stamp, _, name, _, v = item
        last_in = self._last_in
        if stamp > last_in.get(name, stamp - 1):
            last_in[name] = stamp
        if self._warm is not None or self._warm_filter is not None:
            self._warm_start(stamp)
        if self._next_tick is None:  # the first tick: the first multiple of the period at or after this
            self._next_tick = -(-stamp // self._period) * self._period
        self._measure.map(name, stamp, v, self._add)

    def _add(self, name: str, kind: str, stamp: int, z: tuple, r: np.ndarray | None, mount: SensorMount,
             logged: object) -> None:
        """One measurement into the filter (z finite: _arrive; R checked here: a config floor of 0 or an
        infinite receiver std is rejected, `NAME.invalid`). `logged`: R as the event log gives it."""
        if r is not None and not valid_r(r):
            self.reject(f"{name}.invalid")
            return
        f = self.fusion
        if not f.add_validated(kind, stamp, z, r, mount):
            self.reject(f"{name}.{f.last_rejection}")
        elif self.event_log is not None:
            self.event_log.append(("imu", stamp, z[:2], z[2]) if r is None else
                                  (kind, stamp, z, r if logged is None else logged, mount))

    # ------------------------------------------------------------ output

    def _publish_until(self, limit: int, out: list[Output]) -> None:
        """Publish every tick T < limit not yet published (at most one history window of them)."""
        nt = self._next_tick
        if nt is None or nt >= limit:
            return
        p = self._period
        if limit - nt > self._history:
            skip = (limit - nt - self._history) // p
            nt += skip * p
            self.counts["ticks_skipped"] += skip
        snap, next_snap = self._snap_period, self._next_snap
        while nt < limit:
            flags = self.flags_at(nt)
            est = None if flags & NOT_INITIALISED else self.fusion.state_at(nt)
            out.append((STATE_KEY, self.state_message(nt, flags, est)))
            if snap and est is not None and (next_snap is None or nt >= next_snap):
                out.append((FILTER_KEY, self.snapshot_message(est)))
                next_snap = (nt // snap + 1) * snap
            nt += p
        self._next_tick, self._next_snap = nt, next_snap

    def flags_at(self, tick: int) -> int:
        f = self.fusion
        if not f.initialised:
            return NOT_INITIALISED | self._timeout_flags(tick)
        flags = self._timeout_flags(tick)
        fused = f.last_fused()
        newest_fix = max(fused.get("gnss1", -1), fused.get("gnss2", -1))
        if newest_fix < 0 or tick - newest_fix > self._dr_ns:
            flags |= DEAD_RECKONING
        outcomes = f.last_outcomes()
        o1, o2 = outcomes.get("gnss1"), outcomes.get("gnss2")
        if o1 is None or (o2 is not None and o2[0] > o1[0]):
            o1, o2 = o2, o1  # o1: the antenna with the newest outcome
        if o1 is not None and (o1[1] == "gated" or (o2 is not None and o2[0] == o1[0] and o2[1] == "gated")):
            flags |= GNSS_OUTLIER
        if self._measure.wheel_slip:
            flags |= WHEEL_SLIP
        return flags

    def _timeout_flags(self, tick: int) -> int:
        last, flags = self._last_in, 0
        for name, flag, timeout in self._timeout_list:
            t = last.get(name)
            if t is None or tick - t > timeout:
                flags |= flag
        return flags

    def state_message(self, tick: int, flags: int, est: Estimate | None) -> VehicleState:
        """STATE at an output tick from its flags and the filter's estimate there (None: not initialised)."""
        if est is None:
            newest = self._last_in.get("imu", tick)
            return VehicleState(header=Header(stamp=tick), x=np.zeros(6), cov=np.eye(6) * UNINIT_COV,
                                flags=flags, newest_age_ns=tick - newest, accel=np.zeros(2))
        return VehicleState(header=Header(stamp=tick), x=est.x[:6].copy(), cov=est.P[:6, :6].copy(),
                            flags=flags, newest_age_ns=tick - est.newest_ns, accel=np.array(est.accel))

    def snapshot_message(self, est: Estimate) -> FilterSnapshot:
        """The whole filter at an output tick: the same estimate as that tick's STATE."""
        return FilterSnapshot(header=Header(stamp=est.stamp_ns), states=self._states_text, x=est.x.copy(),
                              cov=est.P.copy(), accel=np.array(est.accel))

    def close(self) -> Sequence[Output]:
        """End of input: release what waits in the reorder buffer and publish the ticks it covers."""
        return self._order.close(self._release, self._publish_until)

    def details(self) -> dict[str, float]:
        d: dict[str, float] = {}
        for kind, c in self.fusion.counters().items():
            for what, n in c.items():
                if n:
                    d[f"fusion.{kind}.{what}"] = float(n)
        return d


def _carried(snap: FilterSnapshot, state: VehicleState | None) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """(stamp, x, P, accel) to seed from: the snapshot, or with a newer state (within WARM_MAX_GAP_S) the state's
    planar states with the snapshot's other states regressed on them: the bias error is K e + c, e the planar
    error, K = P_bm P_mm^-1 and c independent of e with covariance P_bb - K P_mb (both from the snapshot), so
    x_b stays, P_bm = K M, P_bb = K M K^T + cov(c) for the state's M: a covariance whatever M is."""
    x0, p0 = np.array(snap.x, dtype=float), np.array(snap.cov, dtype=float)
    newer = state is not None and 0 < state.header.stamp - snap.header.stamp <= WARM_MAX_GAP_S * NS
    if not newer or len(x0) == 6:
        return snap.header.stamp, x0, 0.5 * (p0 + p0.T), snap.accel
    assert state is not None
    m = np.array(state.cov, dtype=float)
    k = np.linalg.solve(p0[:6, :6], p0[:6, 6:]).T
    c = p0[6:, 6:] - k @ p0[:6, 6:]
    p = np.empty_like(p0)
    p[:6, :6] = m
    p[6:, :6] = k @ m
    p[:6, 6:] = p[6:, :6].T
    p[6:, 6:] = k @ m @ k.T + 0.5 * (c + c.T)
    x0[:6] = state.x
    return state.header.stamp, x0, 0.5 * (p + p.T), state.accel
