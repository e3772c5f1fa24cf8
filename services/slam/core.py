"""The SLAM core: estimator states + cone detections in, cone map + corrected pose out.

Inputs: fsd/state (VehicleState, buffered a couple of seconds in the common PoseBuffer) and
fsd/perception/cones (Cones in body at the scan stamp). A scan waits (services/runtime/align.py, bounded) until
a state at or after its stamp has arrived, so a state that is late is waited for, never extrapolated; the same
input gives the same output live and offline. Each scan is a keyframe (except at standstill); its pose in the
estimator's frame is interpolated from the buffered states, and the relative pose between consecutive keyframes
in the buffer's odom frame (the states' twist integrated: services/common/posebuffer.py) is the odometry, so
that the filter's position corrections (decimetres per GNSS fix without corrections) do not enter it.

Odometry noise (an approximation, see `odometry_noise`): the EKF's marginal covariances of two states are
strongly correlated, so the covariance of their relative pose cannot be recovered from them. The relative
motion is the integral of the body velocity over the interval, so we take the EKF's velocity/yaw-rate
covariance times dt^2, plus a floor and a part proportional to the distance and angle driven (unmodelled slip,
speed-scale and yaw-rate bias). Consecutive factors are treated as independent.

In mapping mode every `abs_prior_every`-th keyframe also gets the estimator's absolute pose as a weak prior
(its covariance inflated, since GNSS errors are correlated in time): it bounds the drift of the chain before
the loop closes and keeps the map in enu, the frame the estimator fuses the SLAM pose in.

Modes: mapping (iSAM2 graph, `Mapper`) until the first loop closure plus a margin, then the map is frozen and
the core localises against it (`Localiser`); with a map given at start (skidpad, acceleration) it localises
from the first scan. Outputs: fsd/slam/pose (Pose2D, every scan, in the map frame; in mapping mode that is
enu as the estimator has it; header.frame FROZEN_FRAME while localising on a fixed map) and fsd/slam/map (ConeMap,
every `map_publish_every` scans and at the freeze; header.frame FROZEN_FRAME once the map is fixed: frozen or
given at start).

Restart: fsd/slam/map is latched (services/runtime/latch.py) and an input of SLAM itself, so a restarted SLAM gets
the last map its previous process published (from any node that holds a copy) before any scan, and carries on
with it from its first scan (counted `map_restored`): a frozen map is localised against as a given one is;
otherwise the mapper is seeded with its landmarks (position, covariance as a prior, colour, sightings, id:
services/slam/mapping.py) and the first pose is the estimator's registered onto them, as the Localiser does at
start. When the first scan does not register (`map_restore_unmatched`: too little of the kept map in view, e.g.
the car drove past its end during the outage) the chain starts from the estimator's pose and each keyframe tries
again until one registers (`map_restore_matched_late`); until then the new part of the map is in the estimator's
frame, off the kept part by the change of the estimator's error since the map was started. What the map does not
hold starts anew: the keyframe chain (mapping ends after the loop back to where the restart began), the
tentative landmarks and those seen fewer than `min_sightings` times. A map that arrives after the first Cones
(any recording run offline) or when a map was given at start is ignored (`map_ignored`); an unusable one
(inconsistent shapes, no cones, NaN, a covariance that is not positive definite, duplicate ids, an unknown
colour, a frozen map of fewer than 3 cones) is a counted rejection (`rejected.map_*`).

State time line (issue #18): a state more than `state_jump_s` ahead of the newest is held until the next one
shows whether the states moved on (a gap: it is taken) or not (a wrong stamp: rejected `state_stamp_jump`), so
one bad stamp cannot empty the buffer; a state more than that behind the newest starts the time line again from
it (`state_timeline_reset`). States are kept `state_buffer_s` (10 s) behind the newest: without output delay the
estimator's states run ahead of the cones by the LiDAR's whole latency, which a loaded machine stretches.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from schemas import Header, Message, keys
from schemas.messages import FROZEN_MAP_FRAME, ConeMap, Cones, Pose2D, VehicleState
from services.common.posebuffer import PoseBuffer
from services.runtime.align import AlignParams, Batch, StampAligner
from services.runtime.core import Output, ServiceCore
from services.slam.config import SlamConfig
from services.slam.geometry import between, compose
from services.slam.localisation import Localiser
from services.slam.mapping import N_COLOURS, Mapper, Scan

MIN_RANGE_M = 0.3
# header.frame of a frozen map (localisation mode) and of the poses on it: a restarted SLAM localises against such
# a map instead of mapping on; the estimator fuses only such poses
FROZEN_FRAME = FROZEN_MAP_FRAME


def odometry_noise(cfg: SlamConfig, delta: np.ndarray, dt_s: float, state_cov: np.ndarray) -> np.ndarray:
    """Covariance of a relative pose (dx, dy, dtheta) between two keyframe states (module docstring)."""
    dist = float(np.hypot(delta[0], delta[1]))
    sig_t = cfg.odom_floor_m + cfg.odom_sigma_per_m * dist
    sig_r = cfg.odom_floor_rad + cfg.odom_rad_per_rad * abs(float(delta[2])) + cfg.odom_rad_per_m * dist
    q = np.diag([sig_t**2, sig_t**2, sig_r**2])
    cv = np.asarray(state_cov, float)[3:6, 3:6]
    if np.all(np.isfinite(cv)):
        q = q + dt_s * dt_s * 0.5 * (cv + cv.T)
    return q


def scan_from(msg: Cones, max_range_m: float) -> Scan:
    """Validate a Cones message (ValueError for inconsistent shapes); keep the finite, valid detections in range."""
    n = len(msg.xy)
    if msg.cov.shape != (n, 2, 2) or msg.colour.shape != (n,) or msg.colour_confidence.shape != (n,):
        raise ValueError(f"{n} detections but cov {msg.cov.shape}, colour {msg.colour.shape}, "
                         f"confidence {msg.colour_confidence.shape}")
    r = np.hypot(msg.xy[:, 0], msg.xy[:, 1]) if n else np.zeros(0)
    ok = (np.isfinite(msg.xy).all(1) & np.isfinite(msg.cov).all((1, 2)) & (r >= MIN_RANGE_M) & (r <= max_range_m)
          & (msg.cov[:, 0, 0] > 0) & (msg.cov[:, 1, 1] > 0)
          & (msg.cov[:, 0, 0] * msg.cov[:, 1, 1] > msg.cov[:, 0, 1] * msg.cov[:, 1, 0]))
    return Scan(msg.header.stamp, msg.xy[ok].astype(float), msg.cov[ok].astype(float),
                msg.colour[ok].astype(np.uint8), np.clip(msg.colour_confidence[ok].astype(float), 0.0, 1.0))


def map_problem(m: ConeMap) -> tuple[str, str] | None:
    """Why a received map cannot be started from: (reason, detail), or None when it can."""
    n = len(m.ids)
    if m.xy.shape != (n, 2) or m.cov.shape != (n, 2, 2) or m.colour.shape != (n,) or m.sightings.shape != (n,):
        return "map_shapes", (f"{n} ids but xy {m.xy.shape}, cov {m.cov.shape}, colour {m.colour.shape}, "
                               f"sightings {m.sightings.shape}")
    if n == 0:
        return "map_empty", "a map without cones"
    if not (np.isfinite(m.xy).all() and np.isfinite(m.cov).all()):
        return "map_not_finite", "NaN or infinite position or covariance"
    a, b, c = m.cov[:, 0, 0], m.cov[:, 0, 1], m.cov[:, 1, 1]
    if not (np.allclose(b, m.cov[:, 1, 0]) and (a > 0).all() and (a * c - b * b > 0).all()):
        return "map_cov", "a covariance that is not symmetric positive definite"
    if len(np.unique(m.ids)) != n:
        return "map_ids", "duplicate ids"
    if (m.colour >= N_COLOURS).any():
        return "map_colour", f"colour codes above {N_COLOURS - 1}"
    if m.header.frame == FROZEN_FRAME and n < 3:
        return "map_too_small", f"a frozen map of {n} cones (localisation needs 3)"
    return None


class SlamCore(ServiceCore):
    name = "slam"

    def __init__(self, cfg: SlamConfig | None = None, cone_map: ConeMap | None = None) -> None:
        super().__init__()
        self.cfg = cfg or SlamConfig()
        self.states = PoseBuffer(self.cfg.state_buffer_s)
        self.align: StampAligner[Scan] = StampAligner(AlignParams(self.cfg.align_max_wait_s,
                                                                  self.cfg.align_max_queue))
        self.mapper: Mapper | None = None if cone_map is not None else Mapper(self.cfg)
        self.localiser: Localiser | None = Localiser(cone_map, self.cfg) if cone_map is not None else None
        self.frozen_map: ConeMap | None = cone_map
        self._kf: tuple[int, np.ndarray] | None = None  # (stamp, odom pose) of the last keyframe
        self._kf_enu: tuple[np.ndarray, np.ndarray] | None = None  # its enu pose and state covariance
        self.scans = 0
        self.pose = np.zeros(3)
        self.pose_cov = np.eye(3)
        self._kept_map: ConeMap | None = None  # the previous process's map, started from at the first scan
        self._cones_seen = False
        self._jumped = False  # the state time line started again since the last keyframe (_new_timeline)
        self._ahead: VehicleState | None = None  # a state far ahead of the newest, held for the next (_on_state)
        self.on(keys.STATE, self._on_state)
        self.on(keys.CONES, self._on_cones)
        self.on(keys.SLAM_MAP, self._on_own_map)

    @property
    def mode(self) -> str:
        return "localisation" if self.localiser is not None else "mapping"

    # --- inputs ---------------------------------------------------------------------------------------------
    def _on_state(self, key: str, msg: Message) -> Sequence[Output]:
        assert isinstance(msg, VehicleState)
        x = msg.x
        if not (np.all(np.isfinite(x[:6])) and np.all(np.isfinite(msg.cov[:3, :3]))):
            self.reject("state_not_finite")
            return ()
        stamp, newest = msg.header.stamp, self.states.newest
        jump = round(self.cfg.state_jump_s * 1e9)
        out: list[Output] = []
        if self._ahead is not None:  # the state before this one was far ahead of the others: a gap, or a bad stamp
            ahead, self._ahead = self._ahead, None
            if stamp > ahead.header.stamp:
                out = self._add_state(ahead)
            else:
                self.reject("state_stamp_jump", f"a state at {ahead.header.stamp} between {newest} and {stamp}")
        elif newest is not None and stamp > newest + jump:
            self._ahead = msg  # held until the next state says which (below: the buffer is not cut by it)
            return ()
        if newest is not None and stamp < newest - jump:
            return out + self._new_timeline(stamp, newest, msg)
        return out + self._add_state(msg)

    def _add_state(self, msg: VehicleState) -> list[Output]:
        x, stamp = msg.x, msg.header.stamp
        if not self.states.add(stamp, x[:3], x[3:6], extra=np.asarray(msg.cov, float)):
            self.reject("state_out_of_order", f"stamp {stamp}")
            return []
        return self._released(self.align.advance(stamp))

    def _new_timeline(self, stamp: int, newest: int, msg: VehicleState) -> list[Output]:
        """A state far older than the newest (config.state_jump_s; the estimator reset after a time jump, or a new
        replay into a running stack): the states from its stamp on are dropped and the time line goes on from it,
        where every later state used to be out of order and every scan `no_state` for the rest of the run. Scans
        waiting are processed with the old states first; when none is left before the new one (a jump back beyond
        the buffer), the next keyframe's odometry spans the jump with the estimator's enu poses."""
        out = self._released(self.align.flush())
        self.counts["state_timeline_reset"] += 1
        self.last_error = f"state_timeline_reset: state at {stamp} after one at {newest}"
        self.states.truncate(stamp)  # the states before it stay: their odom frame carries on
        self.align = StampAligner(self.align.params)
        self._jumped = self._kf is not None and not self.states
        return out + self._add_state(msg)

    def _on_cones(self, key: str, msg: Message) -> Sequence[Output]:
        assert isinstance(msg, Cones)
        self._cones_seen = True
        try:
            scan = scan_from(msg, self.cfg.max_range_m)
        except ValueError as e:
            self.reject("bad_cones", str(e))
            return ()
        self.counts["dropped_detections"] += len(msg.xy) - len(scan)
        return self._released(self.align.offer(scan.stamp, scan))

    def _on_own_map(self, key: str, msg: Message) -> Sequence[Output]:
        """The latched last map of this SLAM's previous process: kept for a restart (module doc)."""
        assert isinstance(msg, ConeMap)
        if self._cones_seen or self.frozen_map is not None:  # started already, or localising against a given map
            self.counts["map_ignored"] += 1
            return ()
        problem = map_problem(msg)
        if problem is not None:
            self.reject(*problem)
            return ()
        if self._kept_map is None or msg.header.stamp >= self._kept_map.header.stamp:
            self._kept_map = msg
        return ()

    def _released(self, batch: Batch[Scan]) -> list[Output]:
        """Process the scans the aligner let through (in stamp order); count the ones it gave up on."""
        return batch.apply(self._scan, self.reject, "scan without an estimator state at its stamp")

    def _scan(self, scan: Scan) -> list[Output]:
        st = self.states.at(scan.stamp)
        odom = self.states.at(scan.stamp, frame="odom")
        if st is None or odom is None:  # before the first buffered state (start-up) or older than the horizon
            self.reject("no_state", f"no estimator state around scan stamp {scan.stamp}")
            return []
        state_pose, state_cov = st
        self.scans += 1
        out: list[Output] = []
        if self._kf is None:
            self._first(scan, state_pose, state_cov, odom.pose)
        else:
            self._next(scan, state_pose, state_cov, odom.pose, out)
        hdr = self._map_header(scan.stamp)
        out.append((keys.SLAM_POSE.key(), Pose2D(header=hdr, pose=self.pose.copy(), cov=self.pose_cov.copy())))
        if self.scans % self.cfg.map_publish_every == 0 and not any(k == keys.SLAM_MAP.key() for k, _ in out):
            out.append((keys.SLAM_MAP.key(), self._map_msg(scan.stamp)))
        return out

    def _first(self, scan: Scan, pose: np.ndarray, cov6: np.ndarray, odom: np.ndarray) -> None:
        cov = 0.5 * (cov6[:3, :3] + cov6[:3, :3].T)
        kept, self._kept_map = self._kept_map, None
        if kept is not None:
            self._restore(kept)
        if self.mapper is not None:
            self.mapper.start(pose, cov, scan)  # seeded: registers the scan onto the kept map first
            self.pose, self.pose_cov = self.mapper.pose, self.mapper.cov
            found = not self.mapper.registering
        else:
            assert self.localiser is not None
            c = self.cfg
            self.localiser.reset(pose, cov + np.diag([c.gate_floor_m**2, c.gate_floor_m**2, c.gate_floor_rad**2]))
            found = self.localiser.relocalise(scan, c.loop_search_m)
            self.localiser.update(scan)
            self.pose, self.pose_cov = self.localiser.pose, self.localiser.cov
        if kept is not None and not found:
            self.counts["map_restore_unmatched"] += 1
        self._keyframe(scan.stamp, odom, pose, cov6)

    def _restore(self, kept: ConeMap) -> None:
        """Carry on with the previous process's map: localise against a frozen one, else seed the mapper."""
        if kept.header.frame == FROZEN_FRAME:
            self.localiser = Localiser(kept, self.cfg)
            self.frozen_map = kept
            self.mapper = None
        else:
            assert self.mapper is not None
            self.mapper.seed(kept)
        self.counts["map_restored"] += 1

    def _next(self, scan: Scan, pose: np.ndarray, cov6: np.ndarray, odom: np.ndarray, out: list[Output]) -> None:
        assert self._kf is not None
        t_kf, odom_kf = self._kf
        if self._jumped and self._kf_enu is not None:
            # across a new state time line the odom frames differ: the estimator's enu poses, with both covariances
            enu_kf, cov_kf = self._kf_enu
            delta = between(enu_kf, pose)
            c = np.asarray(cov_kf, float)[:3, :3] + np.asarray(cov6, float)[:3, :3]
            q = odometry_noise(self.cfg, delta, 0.0, cov6) + 0.5 * (c + c.T)
        else:
            # odometry from the odom frame (the twist integrated): the enu poses jump at every GNSS correction
            delta = between(odom_kf, odom)
            q = odometry_noise(self.cfg, delta, (scan.stamp - t_kf) * 1e-9, cov6)
        if self.localiser is None:
            assert self.mapper is not None
            if np.hypot(delta[0], delta[1]) < self.cfg.keyframe_min_m and abs(delta[2]) < self.cfg.keyframe_min_rad:
                self.pose, self.pose_cov = compose(self.mapper.pose, delta), self.mapper.cov + q
                return
            cov3 = 0.5 * (cov6[:3, :3] + cov6[:3, :3].T)
            registering = self.mapper.registering
            self.mapper.step(delta, q, scan, (pose, cov3))
            if registering and not self.mapper.registering:
                self.counts["map_restore_matched_late"] += 1
            self.pose, self.pose_cov = self.mapper.pose, self.mapper.cov
            if self.mapper.ready_to_freeze:
                out.append((keys.SLAM_MAP.key(), self.freeze(scan.stamp)))
        else:
            assert self.localiser is not None
            self.localiser.step(delta, q, scan)
            self.pose, self.pose_cov = self.localiser.pose, self.localiser.cov
        self._keyframe(scan.stamp, odom, pose, cov6)

    def _keyframe(self, stamp: int, odom: np.ndarray, pose: np.ndarray, cov6: np.ndarray) -> None:
        self._kf, self._kf_enu, self._jumped = (stamp, odom), (pose, cov6), False

    # --- modes and output -----------------------------------------------------------------------------------
    def freeze(self, stamp: int = 0) -> ConeMap:
        """End mapping now: polish the graph, keep landmarks seen often enough, localise from here on."""
        if self.localiser is not None:
            assert self.frozen_map is not None
            return self.frozen_map
        assert self.mapper is not None
        cone_map = self.mapper.freeze()
        cone_map.header = Header(stamp, frame=FROZEN_FRAME)
        self.frozen_map = cone_map
        self.localiser = Localiser(cone_map, self.cfg)
        self.localiser.reset(self.mapper.pose, self.mapper.cov)
        self.pose, self.pose_cov = self.mapper.pose, self.mapper.cov
        self.counts["frozen"] += 1
        return cone_map

    def current_map(self) -> ConeMap:
        if self.localiser is not None:
            return self.localiser.cone_map()
        assert self.mapper is not None
        return self.mapper.cone_map(with_cov=False, min_sightings=self.cfg.min_sightings)

    def _map_msg(self, stamp: int) -> ConeMap:
        m = self.current_map()
        m.header = self._map_header(stamp)
        return m

    def _map_header(self, stamp: int) -> Header:
        return Header(stamp, frame=FROZEN_FRAME if self.localiser is not None else "")

    def details(self) -> dict[str, float]:
        d = {"localising": float(self.localiser is not None), "scans": float(self.scans),
             "align.waiting": float(len(self.align)), "align.waited": float(self.align.waited)}
        if self.mapper is not None:
            d |= {"landmarks": float(self.mapper.graph.n_landmarks), "tentatives": float(len(self.mapper.tentatives)),
                  "loops": float(self.mapper.loops)}
        if self.localiser is not None:
            d |= {"map_cones": float(len(self.localiser.map.xy)), "matched": float(self.localiser.matched)}
        return d

    def close(self) -> Sequence[Output]:
        ahead, self._ahead = self._ahead, None
        out = self._add_state(ahead) if ahead is not None else []
        out += self._released(self.align.flush())
        if self._kf is None:
            return out
        m = self.mapper.cone_map(with_cov=True, min_sightings=self.cfg.min_sightings) \
            if self.localiser is None and self.mapper is not None else self.current_map()
        m.header = self._map_header(self._kf[0])
        return [*out, (keys.SLAM_MAP.key(), m)]

