"""Simulated SLAM inputs from the simulator's truth: cone detections and an imperfect estimator state.

SLAM alone, without the LiDAR and the estimator: `fsd bench slam` and the SLAM tests drive the core with these
(controlled noise, fast, exact truth); the whole chain runs in `fsd run` and the pipeline tests. It lives with
the benchmarks because it uses the simulator, which a product service must not import.

- Detections (10 Hz): true cones within `max_range_m` in a forward field of view, isotropic noise
  sigma = sigma0 + k * range, colour right with p_colour (else half UNKNOWN, half a wrong colour), misses with
  p_miss, Poisson false positives per scan. Cones messages arrive `latency_s` after their stamp (so states
  after the scan are already there, as on the car).
- State (100 Hz): dead reckoning of the true body velocity and yaw rate with a slowly varying speed-scale
  error and yaw-rate bias (first-order Gauss-Markov), pulled towards a GNSS-like position and heading that
  carry their own slow Gauss-Markov drift (a complementary filter): bounded, slowly drifting absolute error
  and biased relative motion.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from schemas import Header, Message, keys
from schemas.enums import ConeColour
from schemas.messages import Cones, VehicleState
from services.common.angles import wrap
from services.sim.scenario import TruthSample, run_scenario
from services.sim.sensors import GaussMarkov
from services.sim.track import Track
from services.slam.core import SlamCore
from services.slam.geometry import compose, to_body

SIM_DT = 0.002


@dataclass(frozen=True, slots=True)
class DriveNoise:
    seed: int = 0
    scan_hz: float = 10.0
    state_hz: float = 100.0
    max_range_m: float = 20.0
    fov_rad: float = math.pi
    sigma0_m: float = 0.03
    sigma_per_m: float = 0.005
    p_colour: float = 0.95
    p_miss: float = 0.05
    false_per_scan: float = 0.3
    latency_s: float = 0.03
    scale_sigma: float = 0.01           # speed-scale error (fraction), Gauss-Markov
    yaw_rate_bias_sigma: float = math.radians(0.1)  # what is left of the gyro bias after the EKF's estimate
    bias_tau_s: float = 30.0
    gnss_sigma_m: float = 0.3           # slow GNSS-like drift of the absolute position
    gnss_heading_sigma: float = math.radians(0.3)
    gnss_tau_s: float = 40.0
    gnss_gain: float = 1.0              # [1/s] pull of the state towards the GNSS-like fix


@dataclass(slots=True)
class Drive:
    """inputs: (key, msg) in arrival order; per scan: stamps, true and state poses, lap; truth cones."""

    inputs: list[tuple[str, Message]]
    scan_stamps: np.ndarray
    true_poses: np.ndarray
    state_poses: np.ndarray
    scan_laps: np.ndarray
    cones_xy: np.ndarray
    cones_colour: np.ndarray
    true_sightings: np.ndarray  # per true cone: scans that detected it within 15 m


def _colour(rng: np.random.Generator, true: int, noise: DriveNoise) -> tuple[int, float]:
    if rng.random() < noise.p_colour:
        return true, 0.9
    if rng.random() < 0.5:
        return int(ConeColour.UNKNOWN), 0.0
    others = [c for c in (1, 2, 3, 4) if c != true]
    return int(rng.choice(others)), 0.6


def detect(rng: np.random.Generator, pose: np.ndarray, track: Track, noise: DriveNoise
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One scan from the true pose: (xy, cov, colour, confidence, index of the true cone or -1)."""
    body = to_body(pose, track.cones_xy)
    rng_m = np.hypot(body[:, 0], body[:, 1])
    vis = (rng_m <= noise.max_range_m) & (np.abs(np.arctan2(body[:, 1], body[:, 0])) <= noise.fov_rad / 2)
    vis &= rng.random(len(body)) >= noise.p_miss
    idx = list(np.flatnonzero(vis))
    xy, cols, conf = [], [], []
    for i in idx:
        s = noise.sigma0_m + noise.sigma_per_m * rng_m[i]
        xy.append(body[i] + rng.normal(0.0, s, 2))
        c, p = _colour(rng, int(track.colours[i]), noise)
        cols.append(c)
        conf.append(p)
    for _ in range(rng.poisson(noise.false_per_scan)):
        r = noise.max_range_m * math.sqrt(rng.random())
        a = (rng.random() - 0.5) * noise.fov_rad
        xy.append(np.array([r * math.cos(a), r * math.sin(a)]))
        cols.append(int(rng.integers(1, 5)))
        conf.append(0.5)
        idx.append(-1)
    xy_a = np.array(xy, float).reshape(-1, 2)
    sig = noise.sigma0_m + noise.sigma_per_m * np.hypot(xy_a[:, 0], xy_a[:, 1])
    cov = (sig**2)[:, None, None] * np.eye(2)[None]
    return xy_a, cov, np.array(cols, np.uint8), np.array(conf, np.float32), np.array(idx, int)


class _StateModel:
    """Dead reckoning with biased velocity and yaw rate, pulled towards a drifting GNSS-like fix."""

    def __init__(self, rng: np.random.Generator, noise: DriveNoise, start: np.ndarray) -> None:
        self.n = noise
        self.scale = GaussMarkov(rng, noise.scale_sigma, noise.bias_tau_s, 1)
        self.bias = GaussMarkov(rng, noise.yaw_rate_bias_sigma, noise.bias_tau_s, 1)
        self.gnss = GaussMarkov(rng, noise.gnss_sigma_m, noise.gnss_tau_s, 2)
        self.head = GaussMarkov(rng, noise.gnss_heading_sigma, noise.gnss_tau_s, 1)
        self.pose = start + np.array([*self.gnss.x, self.head.x[0]])
        self.cov = np.diag([noise.gnss_sigma_m**2] * 2 + [noise.gnss_heading_sigma**2, 0.05**2, 0.05**2,
                                                            noise.yaw_rate_bias_sigma**2])

    def step(self, s: TruthSample, dt: float) -> np.ndarray:
        k = 1.0 + float(self.scale.step(dt)[0])
        r = s.yaw_rate + float(self.bias.step(dt)[0])
        self.pose = compose(self.pose, np.array([k * s.vx * dt, k * s.vy * dt, r * dt]))
        fix = np.array([s.x, s.y]) + self.gnss.step(dt)
        head = s.yaw + float(self.head.step(dt)[0])
        g = min(1.0, self.n.gnss_gain * dt)
        self.pose[:2] += g * (fix - self.pose[:2])
        self.pose[2] = wrap(self.pose[2] + g * wrap(head - self.pose[2]))
        return np.array([*self.pose, k * s.vx, k * s.vy, r])


def simulate(track: Track, laps: int, noise: DriveNoise | None = None, t_max: float = 900.0) -> Drive:
    """Drive `laps` laps of `track` and make the SLAM inputs and the truth to score them."""
    noise = noise or DriveNoise()
    rng = np.random.default_rng(noise.seed)
    state_every = round(1.0 / (noise.state_hz * SIM_DT))
    scan_every = round(1.0 / (noise.scan_hz * SIM_DT))
    scan_phase = 2  # scans fall between state stamps: the core interpolates
    lat_ns = int(noise.latency_s * 1e9)
    timed: list[tuple[int, int, str, Message]] = []
    stamps, true_p, state_p, lap = [], [], [], []
    sightings = np.zeros(len(track.cones_xy), int)
    model: _StateModel | None = None
    last_state_t = 0
    x = np.zeros(6)
    for step, s in enumerate(run_scenario(track, laps, dt=SIM_DT, t_max=t_max)):
        pose = np.array([s.x, s.y, s.yaw])
        if model is None:
            model = _StateModel(rng, noise, pose)
        if step % state_every == 0:
            x = model.step(s, (s.t_ns - last_state_t) * 1e-9) if step else np.array([*model.pose, s.vx, s.vy,
                                                                                      s.yaw_rate])
            last_state_t = s.t_ns
            msg = VehicleState(header=Header(s.t_ns), x=x, cov=model.cov.copy(), flags=0, newest_age_ns=0,
                               accel=np.array([s.ax, s.ay]))
            timed.append((s.t_ns, 0, keys.STATE.key(), msg))
        if step % scan_every == scan_phase:
            xy, cov, col, conf, idx = detect(rng, pose, track, noise)
            near = idx[(idx >= 0)][np.hypot(*xy[idx >= 0].T) <= 15.0] if len(idx) else idx
            sightings[near] += 1
            timed.append((s.t_ns + lat_ns, 1, keys.CONES.key(),
                          Cones(header=Header(s.t_ns), xy=xy, cov=cov, colour=col, colour_confidence=conf,
                                points=np.full(len(xy), 20, np.uint16))))
            stamps.append(s.t_ns)
            true_p.append(pose)
            dt = (s.t_ns - last_state_t) * 1e-9
            state_p.append(compose(x[:3], x[3:6] * dt))
            lap.append(s.lap)
    timed.sort(key=lambda e: (e[0], e[1]))
    return Drive([(k, m) for _, _, k, m in timed], np.array(stamps), np.array(true_p), np.array(state_p),
                 np.array(lap), track.cones_xy.copy(), track.colours.astype(np.uint8), sightings)


@dataclass(slots=True)
class CoreRun:
    """What a core made of a Drive: its pose per scan, time per scan update [s], mode per scan, map messages, and
    the mapping graph's work per cones update (services/slam/graph.py `work`: iSAM2 updates, marginals, ...)."""

    poses: np.ndarray
    update_s: np.ndarray
    localising: np.ndarray
    maps: list[Message]
    work: list[Counter[str]] = field(default_factory=list)


def run_core(core: SlamCore, drive: Drive) -> CoreRun:
    """Feed a Drive's inputs through a SlamCore in arrival order, timing each cones update."""
    poses: dict[int, np.ndarray] = {}
    times, loc, maps, work = [], [], [], []
    cones_key, pose_key, map_key = keys.CONES.key(), keys.SLAM_POSE.key(), keys.SLAM_MAP.key()
    for key, msg in drive.inputs:
        before = _work(core)
        t0 = time.perf_counter()
        out = core.handle(key, msg)
        if key == cones_key:
            times.append(time.perf_counter() - t0)
            loc.append(core.mode == "localisation")
            work.append(_work(core) - before)
        for k, m in out:
            if k == pose_key:
                poses[m.header.stamp] = m.pose
            elif k == map_key:
                maps.append(m)
    nan = np.full(3, np.nan)
    return CoreRun(np.array([poses.get(int(s), nan) for s in drive.scan_stamps]), np.array(times),
                   np.array(loc), maps, work)


def _work(core: SlamCore) -> Counter[str]:
    return core.mapper.graph.work.copy() if core.mapper is not None else Counter()
