"""The fast closed loop (issue #16): the product's planner and control cores drive the simulated car through
the car's command path, faster than real time and deterministic.

Every control cycle (10 ms, the DV frames' cycle in deploy/dbc/vehicle.dbc) `ControlCore.tick` publishes
DV_Steer / DV_Throttle / DV_Brake / DV_Status CanCommands; the gateway core encodes them (allow-list, counter,
CRC) into CAN frames, which the simulated car decodes (`DvActuators`, its actuator ECUs) into the vehicle
model's demands (whose actuators lag and rate-limit). `PlannerCore` plans every 100 ms from the map. Both cores
run in an `InProcessStack`: each message to every subscriber but its producer, in order.

Perception: ideal (`TruthFeed`: the truth as the state, the true cones within view as the map; physics alone,
for fast tests) or the stack's own (`StackLoop`, `fsd sim --driver stack`: the simulator's raw streams through
gateway, ins, estimator, lidar and slam in-process; the cores locate the car on the SLAM map with SLAM's pose
and the estimator's odometry). The cores know nothing else of the track: the planner counts laps at the big
orange cones it sees and, after the mission's laps, ends its path `stop_after_m` past the line.
"""

from __future__ import annotations

import copy
import math
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import cast

import numpy as np

from schemas import Header, Message, decode, encode, keys
from schemas import messages as m
from services import registry
from services.common.record import Record
from services.common.timebase import SIM_EPOCH_NS
from services.control.as_state import AsState
from services.control.core import ControlCore, ControlSettings
from services.gateway.dbc_map import DEFAULT_DBC_PATHS, load_dbcs
from services.planner.core import PlannerCore, PlannerSettings
from services.planner.speed_profile import SpeedLimits
from services.runtime.carconfig import CarConfig
from services.runtime.config_section import load_section
from services.runtime.core import SeqStamper, ServiceCore
from services.sim.scenario import Scenario, TruthSample
from services.sim.score import LoopResult, Score
from services.sim.track import Track
from services.sim.vehicle import Command, VehicleParams, VehicleState, kinematics_at

CONTROL_PERIOD_NS = 10_000_000
DRIVEN = ("acceleration", "skidpad", "autocross", "trackdrive")
IDEAL = "ideal (truth state, true cones in view)"
OWN = "stack (SLAM pose + estimator odometry, SLAM map; LiDAR, GNSS, IMU, CAN simulated)"


@dataclass(frozen=True)
class LoopParams:
    view_m: float = 20.0  # ideal perception: the cones within this range and angle are seen
    fov_deg: float = 75.0  # half angle
    stop_after_m: float = 18.0
    crossing_m: float = 3.0  # the car within this of the timing line's centre: a crossing
    state_lost_at_s: float | None = None  # a fault: no state from this simulated time on (the estimator killed)


class InProcessStack:
    """The car's services in one process: each message goes to every core that subscribes to its key (never back
    to the core that made it, as the nodes subscribe), their outputs in turn, first in first out: the live
    system without transport delay, deterministic. `latest` holds the newest message of each key."""

    def __init__(self, config: CarConfig, services: tuple[str, ...] = registry.DEFAULT_UP,
                 extra: tuple[tuple[str, ServiceCore], ...] = ()) -> None:
        self.cores: list[tuple[str, ServiceCore]] = [(n, registry.build(n, config)[0]) for n in services]
        self.cores.extend(extra)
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
        return self.publish(rec.key, decode(rec.key, rec.payload), "")

    def publish(self, key: str, msg: Message, source: str) -> list[tuple[str, Message]]:
        """A message from `source` ("": from outside) through the services; the outputs it caused, in order."""
        queue: deque[tuple[str, Message, str]] = deque([(key, msg, source)])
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


class TruthFeed:
    """Ideal perception: each control cycle the simulator's truth as the state, and the true cones within
    `view_m` / `fov_deg` of the car (remembered once seen) as the map, published into the stack."""

    def __init__(self, track: Track, loop: LoopParams) -> None:
        self.track, self.loop = track, loop
        self.seen = np.zeros(len(track.cones_xy), bool)

    def __call__(self, stack: InProcessStack, now_ns: int, st: VehicleState) -> list[tuple[str, Message]]:
        (x, y), (vx, vy), _ = kinematics_at(st, (0.0, 0.0))
        d = self.track.cones_xy - (x, y)
        dist = np.hypot(d[:, 0], d[:, 1])
        bearing = np.arctan2(d[:, 1], d[:, 0]) - st.yaw
        ahead = np.abs(np.remainder(bearing + math.pi, 2 * math.pi) - math.pi) <= math.radians(self.loop.fov_deg)
        seen = self.seen | ((dist <= self.loop.view_m) & ahead)
        out: list[tuple[str, Message]] = []
        if (seen != self.seen).any():
            self.seen = seen
            n = int(seen.sum())
            cmap = m.ConeMap(header=Header(now_ns, 0, "enu"), ids=np.flatnonzero(seen).astype(np.uint32),
                             xy=self.track.cones_xy[seen], cov=np.zeros((n, 2, 2)),
                             colour=self.track.colours[seen].astype(np.uint8), sightings=np.ones(n, np.uint32))
            out += stack.publish(keys.SLAM_MAP.key(), cmap, "")
        lost = self.loop.state_lost_at_s
        if lost is not None and now_ns - SIM_EPOCH_NS >= round(lost * 1e9):
            return out
        state = m.VehicleState(header=Header(now_ns, 0, "enu"), x=np.array([x, y, st.yaw, vx, vy, st.r]),
                               cov=np.eye(6) * 1e-6, flags=0, newest_age_ns=0, accel=np.zeros(2))
        return out + stack.publish(keys.STATE.key(), state, "")


class LoopDriver:
    """The scenario's commander: every control period the control core's tick, through the gateway core's
    command encoder, as CAN frames to the car's actuators (`DvActuators`); `outputs` keeps what the cycle
    published, for the recording."""

    def __init__(self, stack: InProcessStack, control: ControlCore, actuators: DvActuators, epoch_ns: int,
                 feed: TruthFeed | None = None) -> None:
        self.stack, self.control, self.actuators, self.epoch_ns, self.feed = stack, control, actuators, epoch_ns, feed
        self._next = 0
        self._command = Command(0.0, 0.0, actuators.p.brake_torque_max)
        self.outputs: list[tuple[str, Message]] = []
        self.frames = 0

    def __call__(self, t_ns: int, st: VehicleState) -> Command:
        if t_ns < self._next:
            return self._command
        self._next += CONTROL_PERIOD_NS
        now = self.epoch_ns + t_ns
        if self.feed is not None:
            self.feed(self.stack, now, st)
        for key, msg in self.control.tick(now):
            self.outputs.append((key, msg))
            for okey, omsg in self.stack.publish(key, msg, "control"):
                self.outputs.append((okey, omsg))
                if keys.CAN_TX.matches(okey):
                    frame = cast(m.CanFrame, omsg)
                    self.actuators.on_frame(frame.arbitration_id, bytes(frame.data))
                    self.frames += 1
        self._command = self.actuators.command()
        return self._command


DRIVERLESS_COMMANDS = ("DV_Throttle", "DV_Steer", "DV_Brake", "DV_Status")  # what the control core sends


def driving_config(config: CarConfig) -> CarConfig:
    """The car config with the gateway's command path open for the driving stack's frames when the config left
    it closed (deploy/car.toml's default: the gateway sends nothing it is not told to)."""
    if config.get("services.gateway.command_allow_list", (list, dict), []):
        return config
    data = copy.deepcopy(config.data)
    data.setdefault("services", {}).setdefault("gateway", {})["command_allow_list"] = list(DRIVERLESS_COMMANDS)
    return CarConfig(data, config.path)


def driving_cores(mission: str, laps: int, limits: SpeedLimits | None = None,
                  loop: LoopParams | None = None, config: CarConfig | None = None) -> tuple[PlannerCore, ControlCore]:
    """The planner and control cores of a closed loop: the car config's [services.planner] / [services.control]
    (as `fsd service planner|control` build them; their defaults without a config), the mission and laps set;
    `limits` and `loop` override the speed limits and the stop / crossing distances where given (tests)."""
    plan = load_section(config, "services.planner", PlannerSettings) if config is not None else PlannerSettings()
    ctrl = load_section(config, "services.control", ControlSettings) if config is not None else ControlSettings()
    over: dict[str, object] = {"mission": mission, "laps": laps}
    if loop is not None:
        over.update(stop_after_m=loop.stop_after_m, crossing_m=loop.crossing_m)
    if limits is not None:
        over.update(a_lat=limits.a_lat, a_accel=limits.a_accel, a_brake=limits.a_brake, v_max=limits.v_max)
    return PlannerCore(replace(plan, **over)), ControlCore(replace(ctrl, mission=mission))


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


def run_closed_loop(track: Track, mission: str, driver: str = "stack", laps: int | None = None,
                    t_max_s: float = 900.0, loop: LoopParams | None = None, limits: SpeedLimits | None = None,
                    perception: str = "ideal", config: CarConfig | None = None, seed: int = 0,
                    cores: tuple[PlannerCore, ControlCore] | None = None) -> LoopResult:
    """One run. `driver`: "stack" (the product's planner and control) or "truth" (the simulator's reference
    driver on its line); `perception` (stack only): "ideal" (the truth as state and map, physics alone: fast) or
    "stack" (the simulator's sensors through gateway, ins, estimator, lidar, slam in-process). `cores`: the
    planner and control to drive with, ideal perception (default: `driving_cores`; `fsd bench drive` times them)."""
    if mission not in DRIVEN:
        raise ValueError(f"mission {mission!r}: the closed loop drives {', '.join(DRIVEN)} so far")
    if driver not in ("stack", "truth"):
        raise ValueError(f"driver {driver!r}: expected stack or truth")
    if perception not in ("ideal", "stack"):
        raise ValueError(f"perception {perception!r}: expected ideal or stack")
    laps = track.laps if laps is None else laps
    loop = loop or LoopParams()
    from services.runtime import carconfig

    config = driving_config(config or carconfig.load())
    if perception == "stack" and driver == "stack":
        run = StackLoop(config, track, mission, laps, seed=seed, t_max_s=t_max_s, loop=loop, limits=limits)
        for _ in run.records():
            pass
        return run.result()
    params = VehicleParams()
    score = Score.of(track)
    commander = None
    if driver == "stack":
        planner, control = cores or driving_cores(mission, laps, limits, loop, config)
        stack = InProcessStack(config, ("gateway",), (("planner", planner), ("control", control)))
        commander = LoopDriver(stack, control, DvActuators(params), SIM_EPOCH_NS, TruthFeed(track, loop))
    sc = Scenario(track, laps, params, commander=commander)
    sample: TruthSample = sc.sample()
    k_max = round(t_max_s / sc.dt)
    while sc.k < k_max and not sample.done and not sc.off_course:
        sample = sc.step()
        if sc.k % 5 == 0:  # 200 Hz, the truth's rate in a recording
            score.add(sample.t_ns, sample.x, sample.y, sample.yaw, sample.vx, sample.ay)
    return score.result(mission, driver, bool(sample.done), commander.control.emergencies if commander else 0,
                        sample.t_ns / 1e9, IDEAL if commander else "truth")


class StackLoop:
    """The closed loop on the stack's own perception around a SimEngine (`fsd sim --driver stack`): the
    simulator's records, every service output among them, and the mission's figures from the truth."""

    def __init__(self, config: CarConfig, track: Track, mission: str, laps: int, seed: int = 0,
                 faults: object = None, lidar: bool = True, t_max_s: float = 900.0, loop: LoopParams | None = None,
                 limits: SpeedLimits | None = None) -> None:
        from services.sim.engine import SimEngine

        if mission not in DRIVEN:
            raise ValueError(f"mission {mission!r}: the closed loop drives {', '.join(DRIVEN)} so far")
        self.mission = mission
        config = driving_config(config)
        planner, self.control = driving_cores(mission, laps, limits, loop, config)
        self.stack = InProcessStack(config, registry.DEFAULT_UP, (("planner", planner), ("control", self.control)))
        self.engine = SimEngine(config, track, laps, seed=seed, lidar=lidar, faults=faults,  # type: ignore[arg-type]
                                t_max_s=t_max_s, commander=self._command)
        self.driver = LoopDriver(self.stack, self.control, DvActuators(VehicleParams()), self.engine.epoch_ns)
        self.score = Score.of(track)

    def _command(self, t_ns: int, st: VehicleState) -> Command:
        return self.driver(t_ns, st)

    def records(self) -> Iterator[Record]:
        """What `fsd sim -o` writes, plus each service output (log time: the input's or the control cycle's;
        seq per key)."""
        from services.sim.engine import to_records

        seq = SeqStamper()
        truth_key = keys.TRUTH_STATE.key()

        def encoded(outputs: list[tuple[str, Message]], log_time: int) -> Iterator[Record]:
            for key, msg in outputs:
                seq.stamp(key, msg)
                yield Record(key, encode(msg, key), msg.header.stamp, max(log_time, msg.header.stamp),
                             msg.header.seq)

        for rec in to_records(self.engine):
            if self.driver.outputs:  # the control cycles run while the simulator stepped to this record
                yield from encoded(self.driver.outputs, rec.log_time)
                self.driver.outputs = []
            yield rec
            if rec.key == truth_key:
                ts = decode(rec.key, rec.payload)
                self.score.add(rec.stamp, *ts.pose, float(ts.vel[0]), float(ts.accel[1]))
                continue
            yield from encoded(self.stack.feed(rec), rec.log_time)
        yield from encoded(self.driver.outputs, self.engine.epoch_ns + self.engine.scenario.t_ns)

    def result(self) -> LoopResult:
        sc = self.engine.scenario
        return self.score.result(self.mission, "stack", sc.done, self.control.emergencies, sc.t_ns / 1e9, OWN)
