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
from dataclasses import dataclass, field

import numpy as np

from schemas.enums import ConeColour
from services.control.actuation import CarModel, dv_requests, emergency_requests
from services.control.as_state import AsState, AutonomousSystem
from services.control.pursuit import PathFollower
from services.gateway.commands import DEFAULT_ALLOW_LIST, CommandEncoder
from services.gateway.dbc_map import DEFAULT_DBC_PATHS, load_dbcs
from services.planner.boundaries import midline, resample
from services.planner.speed_profile import SpeedLimits, speed_profile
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
    view_m: float = 20.0
    fov_deg: float = 75.0  # half angle
    stop_after_m: float = 18.0
    crossing_m: float = 3.0  # the car within this of the timing line's centre: a crossing
    go_after_s: float = 5.0  # the rules' READY time before the go signal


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
    """The product's driving stack on idealised perception (module doc); `scenario.commander`."""

    track: Track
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
        self.seen = np.zeros(len(self.track.cones_xy), bool)
        self._next_control = 0
        self._next_plan = 0
        self._command = Command(0.0, 0.0, 500.0)
        self.crossings = 0
        self._near_line = False
        self._finish_xy: np.ndarray | None = None
        self.cross_track: list[float] = []
        self.emergencies = 0

    def __call__(self, t_ns: int, st: VehicleState) -> Command:
        if t_ns < self._next_control:
            return self._command
        self._next_control += CONTROL_PERIOD_NS
        (x, y), (vx, _), _ = kinematics_at(st, (0.0, 0.0))
        self._perceive(x, y, st.yaw)
        sysm = self.system
        if sysm.state is AsState.OFF:
            sysm.arm(self.mission, t_ns)
        sysm.on_state(t_ns, valid=True)
        sysm.go(t_ns) if t_ns >= self.loop.go_after_s * 1e9 else None
        was = sysm.state
        sysm.check(t_ns)
        if sysm.state is AsState.EMERGENCY and was is not AsState.EMERGENCY:
            self.emergencies += 1
        self._count_laps(x, y)
        if sysm.state is AsState.DRIVING and t_ns >= self._next_plan:
            self._next_plan = t_ns + PLAN_PERIOD_NS
            self._plan(x, y, st.yaw, vx)
        requests = self._requests(x, y, st.yaw, vx)
        if self._finish_xy is not None and abs(vx) < 0.05:
            sysm.finished(t_ns, standstill=True)
        requests["DV_Status"] = {"DV_AS_State": float(int(sysm.state))}
        for name, signals in requests.items():
            _, ident, data = self.encoder.encode({"bus": "vehicle", "message": name, "signals": signals})
            self.actuators.on_frame(ident, data)
        self._command = self.actuators.command()
        return self._command

    def _perceive(self, x: float, y: float, yaw: float) -> None:
        d = self.track.cones_xy - (x, y)
        dist = np.hypot(d[:, 0], d[:, 1])
        bearing = np.arctan2(d[:, 1], d[:, 0]) - yaw
        ahead = np.abs(np.remainder(bearing + math.pi, 2 * math.pi) - math.pi) <= math.radians(self.loop.fov_deg)
        self.seen |= (dist <= self.loop.view_m) & ahead

    def _lines(self) -> list[np.ndarray]:
        """Centres of the seen big-orange pairs (the timing lines)."""
        big = self.track.cones_xy[self.seen & (self.track.colours == ConeColour.BIG_ORANGE)]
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
        xy = self.track.cones_xy[self.seen]
        colour = self.track.colours[self.seen]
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


def _hits(track: Track, st: VehicleState, hit: np.ndarray) -> None:
    (x, y), _, _ = kinematics_at(st, (0.0, 0.0))
    c, s = math.cos(st.yaw), math.sin(st.yaw)
    d = track.cones_xy - (x, y)
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    rear, front, half = FOOTPRINT
    hit |= (lx >= rear - CONE_RADIUS) & (lx <= front + CONE_RADIUS) & (np.abs(ly) <= half + CONE_RADIUS)


def run_closed_loop(track: Track, mission: str, driver: str = "stack", laps: int | None = None,
                    t_max_s: float = 900.0, loop: LoopParams | None = None,
                    limits: SpeedLimits | None = None) -> LoopResult:
    """One run; `driver`: "stack" (the product's) or "truth" (the simulator's reference driver on its line)."""
    if mission not in DRIVEN:
        raise ValueError(f"mission {mission!r}: the closed loop drives {', '.join(DRIVEN)} so far")
    laps = track.laps if laps is None else laps
    params = VehicleParams()
    stack = None
    if driver == "stack":
        stack = StackDriver(track, mission, laps, DvActuators(params), limits=limits or SpeedLimits(),
                            loop=loop or LoopParams())
    elif driver != "truth":
        raise ValueError(f"driver {driver!r}: expected stack or truth")
    sc = Scenario(track, laps, params, commander=stack)
    hit = np.zeros(len(track.cones_xy), bool)
    crossings: list[int] = []  # truth: the body origin over a timing line, forwards
    sample: TruthSample = sc.sample()
    errors: list[float] = []
    peak = 0.0
    k_max = round(t_max_s / sc.dt)
    while sc.k < k_max and not sample.done:
        before = sample
        sample = sc.step()
        if any(_crossed(line, before, sample) for line in track.timing_lines):
            crossings.append(sample.t_ns)
        if sc.k % 10 == 0:
            _hits(track, sc.vehicle.state, hit)
            if abs(sample.vx) > 1.0:
                errors.append(_distance_to_polyline(np.array([sample.x, sample.y]), track.centreline, track.closed))
        peak = max(peak, abs(sample.ay))
    times = [(b - a) / 1e9 for a, b in itertools.pairwise(crossings)]
    return LoopResult(mission, driver, bool(sample.done), int(hit.sum()), stack.emergencies if stack else 0,
                      times, float(np.sqrt(np.mean(np.square(errors)))) if errors else math.nan, peak,
                      sample.t_ns / 1e9, "ideal (truth state, true cones in view)" if stack else "truth")


def _crossed(line, a: TruthSample, b: TruthSample) -> bool:
    da, db = line.signed_distance(a.x, a.y), line.signed_distance(b.x, b.y)
    if not da < 0.0 <= db:
        return False
    along = -(b.x - line.centre[0]) * math.sin(line.heading) + (b.y - line.centre[1]) * math.cos(line.heading)
    return abs(along) <= line.half_width
