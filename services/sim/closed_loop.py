"""The fast closed loop (issue #16, first step): the product's planner and controller drive the simulated car
through the car's command path, faster than real time and deterministic.

Each control cycle (10 ms, the DV frames' cycle time in deploy/dbc/vehicle.dbc) the stack reads the car's state,
plans (every 100 ms) a path through the cones seen so far (services/planner), follows it (services/control),
and sends DV_Steer / DV_Throttle / DV_Brake / DV_Status, encoded with counters and CRCs by the gateway's command
encoder and its allow-list. The simulated car decodes those frames (`DvActuators`, the car's actuator ECUs) into
the vehicle model's demands, whose actuators have their own lag and rate limits.

Perception is idealised in this step, and says so in the report: the state is the simulator's truth and the
cones seen are the true cones within `view_m` and `fov_deg` of the car, remembered once seen. The stack's own
estimator, LiDAR and SLAM in the loop are the next step. The stack knows nothing else of the track: laps are
counted at the big orange cones it sees (the timing line), and after the mission's laps it stops
`stop_after_m` past the line.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from schemas import Message, decode, encode, keys
from schemas.enums import ConeColour
from services import registry
from services.common.posebuffer import PoseBuffer
from services.common.record import Record
from services.control.actuation import CarModel, dv_requests, emergency_requests
from services.control.as_state import AsState, AutonomousSystem
from services.control.pursuit import PathFollower
from services.gateway.commands import DEFAULT_ALLOW_LIST, CommandEncoder
from services.gateway.dbc_map import DEFAULT_DBC_PATHS, load_dbcs
from services.planner.boundaries import midline, resample
from services.planner.speed_profile import SpeedLimits, speed_profile
from services.runtime.carconfig import CarConfig
from services.runtime.core import SeqStamper, ServiceCore
from services.sim.scenario import Scenario, TruthSample
from services.sim.track import Track
from services.sim.vehicle import Command, VehicleParams, VehicleState, kinematics_at

CONTROL_PERIOD_NS = 10_000_000
PLAN_PERIOD_NS = 100_000_000
CONE_RADIUS = 0.114  # small cone base 228 mm
FOOTPRINT = (-1.55, 0.75, 0.71)  # body frame (origin: the IMU, 0.45 m ahead of the CoG): rear tyres' back edge, front
# wing, half the front track plus half a tyre [m]
DRIVEN = ("acceleration", "autocross", "trackdrive")  # skidpad's figure eight: not yet


@dataclass(frozen=True)
class LoopParams:
    view_m: float = 20.0  # ideal perception: the cones within this range and angle are seen
    fov_deg: float = 75.0  # half angle
    stop_after_m: float = 18.0
    crossing_m: float = 3.0  # the car within this of the timing line's centre: a crossing


Pose = tuple[float, float, float, float]  # x, y, yaw of the body origin, v_x


class Perception(Protocol):
    """What the driving stack knows: its pose and the cones (in its own frame), and when its last state came."""

    label: str
    arrived_ns: int  # control time at which the newest state arrived (the watchdog's input)

    def observe(self, t_ns: int, st: VehicleState) -> tuple[Pose | None, np.ndarray, np.ndarray]: ...


class IdealPerception:
    """The simulator's truth as the state, the true cones within view as the map, remembered once seen."""

    label = "ideal (truth state, true cones in view)"

    def __init__(self, track: Track, loop: LoopParams) -> None:
        self.track, self.loop = track, loop
        self.seen = np.zeros(len(track.cones_xy), bool)
        self.arrived_ns = 0

    def observe(self, t_ns: int, st: VehicleState) -> tuple[Pose | None, np.ndarray, np.ndarray]:
        (x, y), (vx, _), _ = kinematics_at(st, (0.0, 0.0))
        d = self.track.cones_xy - (x, y)
        dist = np.hypot(d[:, 0], d[:, 1])
        bearing = np.arctan2(d[:, 1], d[:, 0]) - st.yaw
        ahead = np.abs(np.remainder(bearing + math.pi, 2 * math.pi) - math.pi) <= math.radians(self.loop.fov_deg)
        self.seen |= (dist <= self.loop.view_m) & ahead
        self.arrived_ns = t_ns
        return (x, y, st.yaw, vx), self.track.cones_xy[self.seen], self.track.colours[self.seen]


class StackPerception:
    """The stack's own: where the car is on the SLAM map, as SLAM's last pose carried forward by the
    estimator's odometry since (REP 105: map -> odom -> body; the estimator's enu position follows GNSS, whose
    error wanders metres against the map), the estimator's state until SLAM has a pose; the SLAM map as the
    cones. Fed by an `InProcessStack` on the simulator's raw streams."""

    label = "stack (SLAM pose + estimator odometry, SLAM map; LiDAR, GNSS, IMU, CAN simulated)"

    def __init__(self, stack: InProcessStack, epoch_ns: int) -> None:
        self.stack, self.epoch_ns = stack, epoch_ns
        self.arrived_ns = 0
        self.states = PoseBuffer(horizon_s=3.0, max_extrapolation_s=0.25)
        self._stamp: int | None = None

    def observe(self, t_ns: int, st: VehicleState) -> tuple[Pose | None, np.ndarray, np.ndarray]:
        state = self.stack.latest.get(keys.STATE.key())
        cmap = self.stack.latest.get(keys.SLAM_MAP.key())
        xy = cmap.xy if cmap is not None else np.zeros((0, 2))
        colour = cmap.colour if cmap is not None else np.zeros(0, np.uint8)
        if state is None:
            return None, xy, colour
        if state.header.stamp != self._stamp:
            self._stamp, self.arrived_ns = state.header.stamp, t_ns
            self.states.add(state.header.stamp, state.x[:3], state.x[3:6])
        now = self.epoch_ns + t_ns
        odom_now = self.states.at(now, "odom")
        if odom_now is None:
            return None, xy, colour
        pose = self.stack.latest.get(keys.SLAM_POSE.key())
        odom_then = self.states.at(pose.header.stamp, "odom") if pose is not None else None
        if odom_then is None:  # no SLAM pose yet (or an old one): the estimator's own
            enu = self.states.at(now, "enu")
            base, rel = enu.pose, np.zeros(3)
        else:
            base, rel = np.asarray(pose.pose, float), _relative(odom_then.pose, odom_now.pose)
        c, s = math.cos(base[2]), math.sin(base[2])
        x, y = base[0] + c * rel[0] - s * rel[1], base[1] + s * rel[0] + c * rel[1]
        return (x, y, base[2] + rel[2], float(state.x[3])), xy, colour


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """b in the frame of a (x, y, yaw)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, b[2] - a[2]])


class InProcessStack:
    """The car's services in one process: each record goes to every core that subscribes to its key (never back
    to the core that made it, as the nodes subscribe), their outputs in turn, first in first out: the live
    system without transport delay, deterministic. `latest` holds the newest message of each key."""

    def __init__(self, config: CarConfig, services: tuple[str, ...] = registry.DEFAULT_UP) -> None:
        self.cores: list[tuple[str, ServiceCore]] = [(n, registry.build(n, config)[0]) for n in services]
        self._subs: dict[str, list[tuple[str, ServiceCore]]] = {}
        self.latest: dict[str, Message] = {}
        self.outputs: Counter = Counter()

    def _subscribers(self, key: str) -> list[tuple[str, ServiceCore]]:
        subs = self._subs.get(key)
        if subs is None:
            subs = self._subs[key] = [(n, c) for n, c in self.cores if c.handler_for(key) is not None]
        return subs

    def feed(self, rec: Record) -> list[tuple[str, Message]]:
        """One record through the services; every output it caused, in order."""
        queue: deque[tuple[str, Message, str]] = deque([(rec.key, decode(rec.key, rec.payload), "")])
        out: list[tuple[str, Message]] = []
        while queue:
            key, msg, source = queue.popleft()
            self.latest[key] = msg
            for name, core in self._subscribers(key):
                if name != source:
                    for okey, omsg in core.handle_safely(key, msg):
                        self.outputs[okey] += 1
                        out.append((okey, omsg))
                        queue.append((okey, omsg, name))
        return out


class DvActuators:
    """The car's side of the command path: DV_* frames in (bytes as on the bus), the vehicle model's demand out.
    A frame that does not decode is counted, and the last good demand stays."""

    def __init__(self, params: VehicleParams) -> None:
        self.db = load_dbcs(DEFAULT_DBC_PATHS)["vehicle"]
        self.p = params
        self.values: dict[str, float] = {"DV_Steer_AngleReq": 0.0, "DV_Throttle_Req": 0.0, "DV_Brake_Req": 0.0}
        self.frames = 0
        self.bad = 0
        self.as_state = int(AsState.OFF)

    def on_frame(self, ident: int, data: bytes) -> None:
        try:
            decoded = self.db.decode_message(ident, data, decode_choices=False)
        except Exception:  # cantools raises several types for a bad frame
            self.bad += 1
            return
        self.frames += 1
        if "DV_AS_State" in decoded:
            self.as_state = int(decoded["DV_AS_State"])
        self.values.update({k: float(v) for k, v in decoded.items() if k in self.values})

    def command(self) -> Command:
        p, v = self.p, self.values
        if self.as_state == AsState.EMERGENCY:  # the EBS: full brakes whatever was asked
            return Command(0.0, 0.0, p.brake_torque_max)
        brake_pa = v["DV_Brake_Req"] * 1e5
        return Command(math.radians(v["DV_Steer_AngleReq"]), v["DV_Throttle_Req"] / 100.0 * p.drive_torque_max,
                       brake_pa * p.brake_gain_front / p.brake_split_front)


@dataclass
class StackDriver:
    """The product's driving stack on a `Perception` (module doc); the scenario's commander."""

    perception: Perception
    mission: str
    laps: int
    actuators: DvActuators
    car: CarModel = field(default_factory=CarModel)
    limits: SpeedLimits = field(default_factory=SpeedLimits)
    loop: LoopParams = field(default_factory=LoopParams)

    def __post_init__(self) -> None:
        self.follower = PathFollower()
        self.encoder = CommandEncoder(load_dbcs(DEFAULT_DBC_PATHS), DEFAULT_ALLOW_LIST)
        self.system = AutonomousSystem()
        self._next_control = 0
        self._next_plan = 0
        self._command = Command(0.0, 0.0, 500.0)
        self.crossings = 0
        self._near_line = False
        self._finish_xy: np.ndarray | None = None
        self._cones = (np.zeros((0, 2)), np.zeros(0))
        self.emergencies = 0

    def __call__(self, t_ns: int, st: VehicleState) -> Command:
        if t_ns < self._next_control:
            return self._command
        self._next_control += CONTROL_PERIOD_NS
        pose, *cones = self.perception.observe(t_ns, st)
        self._cones = (cones[0], cones[1])
        sysm = self.system
        if pose is None:  # no state yet: the system is not armed, the brakes hold
            self._send({**emergency_requests(self.car), "DV_Status": {"DV_AS_State": float(int(sysm.state))}})
            return self._command
        x, y, yaw, vx = pose
        if sysm.state is AsState.OFF:
            sysm.arm(self.mission, t_ns)
        sysm.on_state(self.perception.arrived_ns, valid=True)
        sysm.go(t_ns)
        was = sysm.state
        sysm.check(t_ns)
        if sysm.state is AsState.EMERGENCY and was is not AsState.EMERGENCY:
            self.emergencies += 1
        self._count_laps(x, y)
        if sysm.state is AsState.DRIVING and t_ns >= self._next_plan:
            self._next_plan = t_ns + PLAN_PERIOD_NS
            self._plan(x, y, yaw, vx)
        requests = self._requests(x, y, yaw, vx)
        if self._finish_xy is not None and abs(vx) < 0.05:
            sysm.finished(t_ns, standstill=True)
        self._send({**requests, "DV_Status": {"DV_AS_State": float(int(sysm.state))}})
        return self._command

    def _send(self, requests: dict[str, dict[str, float]]) -> None:
        """Each request through the gateway's command encoder (allow-list, counter, CRC) to the car's side."""
        for name, signals in requests.items():
            _, ident, data = self.encoder.encode({"bus": "vehicle", "message": name, "signals": signals})
            self.actuators.on_frame(ident, data)
        self._command = self.actuators.command()

    def _lines(self) -> list[np.ndarray]:
        """Centres of the seen big-orange pairs (the timing lines)."""
        xy, colour = self._cones
        big = xy[colour == ConeColour.BIG_ORANGE]
        centres: list[list[np.ndarray]] = []
        for c in big:
            for group in centres:
                if np.hypot(*(group[0] - c)) < 6.0:
                    group.append(c)
                    break
            else:
                centres.append([c])
        return [np.mean(g, axis=0) for g in centres]

    def _count_laps(self, x: float, y: float) -> None:
        near = next((c for c in self._lines() if np.hypot(c[0] - x, c[1] - y) < self.loop.crossing_m), None)
        if near is not None and not self._near_line:
            self.crossings += 1
            needed = 2 if self.mission == "acceleration" else self.laps + 1
            if self.crossings >= needed and self._finish_xy is None:
                self._finish_xy = near
        self._near_line = near is not None

    def _plan(self, x: float, y: float, yaw: float, vx: float) -> None:
        xy, colour = self._cones
        path = midline(xy, colour, np.array([x, y]), yaw)
        if len(path) < 2:
            return
        path = resample(np.vstack([[x, y], path]))
        if self._finish_xy is not None:  # stop stop_after_m past the line
            s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
            past = float(np.hypot(*(self._finish_xy - (x, y))))
            path = path[s <= max(self.loop.stop_after_m - past, 1.0)]
            if len(path) < 2:
                path = np.vstack([[x, y], [x + math.cos(yaw), y + math.sin(yaw)]])
        self.follower.set_path(path, speed_profile(path, False, self.limits, v_start=max(vx, 0.0)), closed=False)

    def _requests(self, x: float, y: float, yaw: float, vx: float) -> dict[str, dict[str, float]]:
        if self.system.state is AsState.EMERGENCY:
            return emergency_requests(self.car)
        req = self.follower.request(x, y, yaw, vx) if self.system.state is AsState.DRIVING else None
        if req is None or self.system.state is AsState.FINISHED:
            return dv_requests(self.car, 0.0, -3.0, vx) if vx > 0.05 else emergency_requests(self.car)
        return dv_requests(self.car, req.steer, req.accel, vx)


@dataclass
class LoopResult:
    mission: str
    driver: str
    completed: bool
    cones_hit: int
    emergency_stops: int
    lap_times_s: list[float]
    cross_track_rmse_m: float
    peak_lat_accel_mps2: float
    time_s: float
    perception: str = "ideal (truth state, true cones in view)"

    def summary(self) -> dict:
        return {"mission": self.mission, "driver": self.driver, "completed": self.completed,
                "cones_hit": self.cones_hit, "emergency_stops": self.emergency_stops,
                "lap_times_s": [round(t, 3) for t in self.lap_times_s],
                "cross_track_rmse_m": round(self.cross_track_rmse_m, 4),
                "peak_lat_accel_mps2": round(self.peak_lat_accel_mps2, 3), "time_s": round(self.time_s, 3),
                "perception": self.perception}


def _distance_to_polyline(p: np.ndarray, poly: np.ndarray, closed: bool) -> float:
    a = poly if not closed else np.vstack([poly, poly[:1]])
    u, v = a[:-1], a[1:]
    uv = v - u
    t = np.clip(np.einsum("ij,ij->i", p - u, uv) / np.maximum(np.einsum("ij,ij->i", uv, uv), 1e-12), 0, 1)
    q = u + t[:, None] * uv
    return float(np.min(np.hypot(*(q - p).T)))


class Score:
    """The run's figures from the truth at the body origin (every sample given to `add`)."""

    def __init__(self, track: Track) -> None:
        self.track = track
        self.hit = np.zeros(len(track.cones_xy), bool)
        self.crossings: list[int] = []
        self.errors: list[float] = []
        self.peak = 0.0
        self._last: tuple[float, float] | None = None
        self._n = 0

    def add(self, t_ns: int, x: float, y: float, yaw: float, vx: float, ay: float) -> None:
        if self._last is not None and any(_crossed(line, self._last, (x, y)) for line in self.track.timing_lines):
            self.crossings.append(t_ns)
        self._last = (x, y)
        self.peak = max(self.peak, abs(ay))
        self._n += 1
        if self._n % 2:
            return
        c, s = math.cos(yaw), math.sin(yaw)
        d = self.track.cones_xy - (x, y)
        lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        rear, front, half = FOOTPRINT
        self.hit |= (lx >= rear - CONE_RADIUS) & (lx <= front + CONE_RADIUS) & (np.abs(ly) <= half + CONE_RADIUS)
        if abs(vx) > 1.0:
            self.errors.append(_distance_to_polyline(np.array([x, y]), self.track.centreline, self.track.closed))

    def result(self, mission: str, driver: str, completed: bool, emergencies: int, t_s: float,
               perception: str) -> LoopResult:
        times = [(b - a) / 1e9 for a, b in itertools.pairwise(self.crossings)]
        rmse = float(np.sqrt(np.mean(np.square(self.errors)))) if self.errors else math.nan
        return LoopResult(mission, driver, completed, int(self.hit.sum()), emergencies, times, rmse, self.peak, t_s,
                          perception)


def _crossed(line, a: tuple[float, float], b: tuple[float, float]) -> bool:
    if not line.signed_distance(*a) < 0.0 <= line.signed_distance(*b):
        return False
    along = -(b[0] - line.centre[0]) * math.sin(line.heading) + (b[1] - line.centre[1]) * math.cos(line.heading)
    return abs(along) <= line.half_width


def run_closed_loop(track: Track, mission: str, driver: str = "stack", laps: int | None = None,
                    t_max_s: float = 900.0, loop: LoopParams | None = None, limits: SpeedLimits | None = None,
                    perception: str = "ideal", config: CarConfig | None = None, seed: int = 0) -> LoopResult:
    """One run. `driver`: "stack" (the product's) or "truth" (the simulator's reference driver on its line);
    `perception` (stack only): "ideal" (truth state and cones, physics alone: fast) or "stack" (the simulator's
    sensors through the car's services in-process: gateway, ins, estimator, lidar, slam)."""
    if mission not in DRIVEN:
        raise ValueError(f"mission {mission!r}: the closed loop drives {', '.join(DRIVEN)} so far")
    if driver not in ("stack", "truth"):
        raise ValueError(f"driver {driver!r}: expected stack or truth")
    if perception not in ("ideal", "stack"):
        raise ValueError(f"perception {perception!r}: expected ideal or stack")
    laps = track.laps if laps is None else laps
    loop = loop or LoopParams()
    params = VehicleParams()
    score = Score(track)

    def driver_for(seen: Perception) -> StackDriver:
        return StackDriver(seen, mission, laps, DvActuators(params), limits=limits or SpeedLimits(), loop=loop)

    if perception == "stack" and driver == "stack":
        from services.runtime import carconfig

        run = StackLoop(config or carconfig.load(), track, mission, laps, seed=seed, t_max_s=t_max_s, loop=loop,
                        limits=limits)
        for _ in run.records():
            pass
        return run.result()
    stack_driver = driver_for(IdealPerception(track, loop)) if driver == "stack" else None
    sc = Scenario(track, laps, params, commander=stack_driver)
    sample: TruthSample = sc.sample()
    k_max = round(t_max_s / sc.dt)
    while sc.k < k_max and not sample.done:
        sample = sc.step()
        if sc.k % 5 == 0:  # 200 Hz, the truth's rate in a recording
            score.add(sample.t_ns, sample.x, sample.y, sample.yaw, sample.vx, sample.ay)
    return score.result(mission, driver, bool(sample.done), stack_driver.emergencies if stack_driver else 0,
                        sample.t_ns / 1e9, stack_driver.perception.label if stack_driver else "truth")


class StackLoop:
    """The closed loop on the stack's own perception around a SimEngine (`fsd sim --driver stack`): the
    simulator's records, the services' outputs among them, and the mission's figures from the truth."""

    def __init__(self, config: CarConfig, track: Track, mission: str, laps: int, seed: int = 0,
                 faults: object = None, lidar: bool = True, t_max_s: float = 900.0, loop: LoopParams | None = None,
                 limits: SpeedLimits | None = None) -> None:
        from services.sim.engine import SimEngine

        if mission not in DRIVEN:
            raise ValueError(f"mission {mission!r}: the closed loop drives {', '.join(DRIVEN)} so far")
        self.mission = mission
        self.stack = InProcessStack(config)
        self.engine = SimEngine(config, track, laps, seed=seed, lidar=lidar, faults=faults,  # type: ignore[arg-type]
                                t_max_s=t_max_s, commander=self._command)
        self.driver = StackDriver(StackPerception(self.stack, self.engine.epoch_ns), mission, laps,
                                  DvActuators(VehicleParams()), limits=limits or SpeedLimits(),
                                  loop=loop or LoopParams())
        self.score = Score(track)

    def _command(self, t_ns: int, st: VehicleState) -> Command:
        return self.driver(t_ns, st)

    def records(self) -> Iterator[Record]:
        """What `fsd sim -o` writes, plus each service output (log time: the input's; seq per key)."""
        from services.sim.engine import to_records

        seq = SeqStamper()
        truth_key = keys.TRUTH_STATE.key()
        for rec in to_records(self.engine):
            yield rec
            if rec.key == truth_key:
                ts = decode(rec.key, rec.payload)
                self.score.add(rec.stamp, *ts.pose, float(ts.vel[0]), float(ts.accel[1]))
                continue
            for key, msg in self.stack.feed(rec):
                seq.stamp(key, msg)
                yield Record(key, encode(msg, key), msg.header.stamp, rec.log_time, msg.header.seq)

    def result(self) -> LoopResult:
        sc = self.engine.scenario
        return self.score.result(self.mission, "stack", sc.done, self.driver.emergencies, sc.t_ns / 1e9,
                                 self.driver.perception.label)
