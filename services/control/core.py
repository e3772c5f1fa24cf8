"""The control core: the path and the car's state in, the DV_* commands out, at a fixed rate.

Inputs: fsd/state, fsd/slam/pose (the car on the map: services/common/localise.py), fsd/planner/path. The
commands leave on `tick(now_ns)`, every `period_s` (the DV frames' 10 ms cycle in deploy/dbc/vehicle.dbc): the
node's timer calls it live, the closed loop at the simulator's time (the watchdog needs a clock; a core has no
other). Each tick: the autonomous system's state machine (arm at the first state, go after the rules' READY
time, the watchdog), the path follower's request, the DV_Steer / DV_Throttle / DV_Brake / DV_Status
CanCommands on fsd/cmd/can/<bus>, which the gateway encodes (allow-list, counter, CRC) and writes to the bus;
the AS status on fsd/control/status when it changes. EMERGENCY: full brakes, wheels straight.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import cast

from schemas import Header, Message, keys
from schemas import messages as m
from services.common.localise import MapLocaliser
from services.control.actuation import CarModel, dv_requests, emergency_requests
from services.control.as_state import MISSIONS, AsState, AutonomousSystem, WatchdogParams
from services.control.pursuit import FollowerParams, PathFollower
from services.runtime.core import Output, ServiceCore

STANDSTILL = 0.05  # [m/s]


@dataclass(frozen=True, slots=True)
class ControlSettings:
    """[services.control]: the mission, the command bus, the cycle, the product's model of the car, the path
    follower's and the watchdog's parameters (sub-tables car, follower, watchdog)."""

    mission: str = "autocross"
    bus: str = "vehicle"
    period_s: float = 0.01
    car: CarModel = field(default_factory=CarModel)
    follower: FollowerParams = field(default_factory=FollowerParams)
    watchdog: WatchdogParams = field(default_factory=WatchdogParams)
    # arm (OFF -> READY) only once the state has been fresh (within the watchdog's state_timeout_s) for this
    # long: a live stack's start-up (imports, first sweeps) delays states by more than the timeout at first
    arm_after_s: float = 0.0
    # the services whose health (fsd/health/<service>, once a second) the watchdog wants: one silent for the
    # watchdog's heartbeat_timeout_s is an emergency (the state, the SLAM pose and the path have their own)
    heartbeats: tuple[str, ...] = ("gateway", "ins", "estimator", "lidar", "slam", "planner")

    def __post_init__(self) -> None:
        if self.mission not in MISSIONS:
            raise ValueError(f"mission: {self.mission!r} is none of {', '.join(MISSIONS)}")
        if not self.period_s > 0 or self.arm_after_s < 0:
            raise ValueError("period_s must be > 0 and arm_after_s >= 0")


class ControlCore(ServiceCore):
    name = "control"

    def __init__(self, settings: ControlSettings | None = None) -> None:
        super().__init__()
        self.settings = settings or ControlSettings()
        self.localiser = MapLocaliser()
        self.follower = PathFollower(self.settings.follower)
        self.system = AutonomousSystem(self.settings.watchdog)
        self.tick_period_ns = round(self.settings.period_s * 1e9)  # the node calls tick() at this period
        self.finishing = False
        self.vx = 0.0
        self.emergencies = 0
        self._reported: tuple[int, str] | None = None
        self._state_stamp: int | None = None
        self._fresh_since: int | None = None  # the state fresh at every tick since
        self._now: int | None = None  # the last cycle's time: inputs without a time of this clock are dated by it
        self.on(keys.STATE, self._on_state)
        self.on(keys.SLAM_POSE, self._on_pose)
        self.on(keys.PLANNED_PATH, self._on_path)
        self.on(keys.HEALTH, self._on_health)

    def _on_state(self, key: str, msg: Message) -> Sequence[Output]:
        s = cast(m.VehicleState, msg)
        self.localiser.add_state(s.header.stamp, s.x)
        self.vx = float(s.x[3])
        self._state_stamp = s.header.stamp
        self.system.on_state(s.header.stamp, valid=True)
        return ()

    def _on_pose(self, key: str, msg: Message) -> Sequence[Output]:
        p = cast(m.Pose2D, msg)
        self.localiser.add_slam_pose(p.header.stamp, p.pose)
        self.system.on_pose(p.header.stamp)
        return ()

    def _on_path(self, key: str, msg: Message) -> Sequence[Output]:
        p = cast(m.PlannedPath, msg)
        self.follower.set_path(p.xy, p.speed, p.closed)
        self.finishing = bool(p.finishing)
        if self._now is not None:
            self.system.on_path(self._now)
        return ()

    def _on_health(self, key: str, msg: Message) -> Sequence[Output]:
        """A heartbeat, dated by the control's own clock (health stamps are the sender's wall clock)."""
        h = cast(m.Health, msg)
        if h.service in self.settings.heartbeats and self._now is not None:
            self.system.on_heartbeat(h.service, self._now)
        return ()

    def tick(self, now_ns: int) -> list[Output]:
        """One control cycle at now_ns (the global time base): the commands and, on a change, the status."""
        sysm = self.system
        self._now = now_ns
        pose = self.localiser.pose_at(now_ns)
        if pose is not None and sysm.state is AsState.OFF and self._settled(now_ns):
            sysm.arm(self.settings.mission, now_ns)
        sysm.go(now_ns)
        was = sysm.state
        sysm.check(now_ns)
        if sysm.state is AsState.EMERGENCY and was is not AsState.EMERGENCY:
            self.emergencies += 1
        if self.finishing and abs(self.vx) < STANDSTILL:
            sysm.finished(now_ns, standstill=True)
        requests = self._requests(pose)
        requests["DV_Status"] = {"DV_AS_State": float(int(sysm.state))}
        bus = self.settings.bus
        out: list[Output] = [(keys.CAN_COMMAND.key(bus), m.CanCommand(header=Header(now_ns, 0, ""), bus=bus,
                                                                       message=name, signals=signals))
                             for name, signals in requests.items()]
        status = (int(sysm.state), sysm.reason)
        if status != self._reported:
            self._reported = status
            out.append((keys.AS_STATUS.key(), m.AutonomousStatus(header=Header(now_ns, 0, ""), state=status[0],
                                                                   mission=sysm.mission, reason=sysm.reason)))
        return out

    def _settled(self, now_ns: int) -> bool:
        """The state has been fresh at every tick for arm_after_s."""
        st = self._state_stamp
        if st is None or now_ns - st > self.settings.watchdog.state_timeout_s * 1e9:
            self._fresh_since = None
            return False
        self._fresh_since = now_ns if self._fresh_since is None else self._fresh_since
        return now_ns - self._fresh_since >= self.settings.arm_after_s * 1e9

    def _requests(self, pose) -> dict[str, dict[str, float]]:  # type: ignore[no-untyped-def]
        car, sysm = self.settings.car, self.system
        if sysm.state is AsState.EMERGENCY or pose is None:
            return emergency_requests(car)
        req = self.follower.request(float(pose[0]), float(pose[1]), float(pose[2]), self.vx) \
            if sysm.state is AsState.DRIVING else None
        if req is None or sysm.state is AsState.FINISHED:
            return dv_requests(car, 0.0, -3.0, self.vx) if self.vx > STANDSTILL else emergency_requests(car)
        return dv_requests(car, req.steer, req.accel, self.vx)

    def details(self) -> dict[str, float]:
        return {"as_state": float(int(self.system.state)), "emergencies": float(self.emergencies)}
