"""The autonomous system's state machine (FS rules DV 2.x, `DV_AS_State` of deploy/dbc/vehicle.dbc): OFF ->
READY (a mission selected, the system armed) -> DRIVING (the go signal, no earlier than `ready_min_s` after
READY) -> FINISHED (the mission done and the car at rest), and EMERGENCY from READY or DRIVING when the watchdog
trips: no state for `state_timeout_s`, a state flagged invalid, a heartbeat of a needed service older than
`heartbeat_timeout_s`, or (trackdrive, map frozen) the SLAM pose lost for `pose_timeout_s`. EMERGENCY and
FINISHED are final until the system is reset (OFF). Pure: every call takes the time (ns) it is asked at.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

NS = 1_000_000_000


class AsState(IntEnum):  # the DBC's values
    OFF = 1
    READY = 2
    DRIVING = 3
    EMERGENCY = 4
    FINISHED = 5


MISSIONS = ("acceleration", "skidpad", "autocross", "trackdrive")


@dataclass(frozen=True, slots=True)
class WatchdogParams:
    state_timeout_s: float = 0.1
    heartbeat_timeout_s: float = 3.0  # the services' health comes once a second: two beats missed
    pose_timeout_s: float = 0.5
    path_timeout_s: float = 1.0  # DRIVING without a new planned path for this long: the planner is gone
    ready_min_s: float = 5.0  # rules: the go signal is accepted 5 s after READY at the earliest


@dataclass
class AutonomousSystem:
    params: WatchdogParams = field(default_factory=WatchdogParams)
    state: AsState = AsState.OFF
    mission: str = ""
    reason: str = ""  # why the last transition happened (the emergency's cause)
    _since: int = 0
    _last_state: int | None = None
    _beats: dict[str, int] = field(default_factory=dict)
    _needs_pose: bool = False
    _last_pose: int | None = None
    _last_path: int | None = None

    def _go(self, state: AsState, t: int, reason: str) -> AsState:
        self.state, self._since, self.reason = state, t, reason
        return state

    def arm(self, mission: str, t: int) -> AsState:
        if mission not in MISSIONS:
            raise ValueError(f"unknown mission {mission!r}; known: {', '.join(MISSIONS)}")
        if self.state is AsState.OFF:
            self.mission = mission
            self._go(AsState.READY, t, f"armed for {mission}")
        return self.state

    def go(self, t: int) -> AsState:
        """The go signal; ignored before READY has lasted ready_min_s."""
        if self.state is AsState.READY and t - self._since >= self.params.ready_min_s * NS:
            self._go(AsState.DRIVING, t, "go")
        return self.state

    def reset(self, t: int) -> AsState:
        self._beats.clear()
        self._last_state = self._last_pose = self._last_path = None
        self._needs_pose = False
        return self._go(AsState.OFF, t, "reset")

    def on_state(self, t: int, valid: bool) -> None:
        if not valid:
            self._trip(t, "state flagged invalid")
        self._last_state = t

    def on_heartbeat(self, service: str, t: int) -> None:
        self._beats[service] = t

    def on_pose(self, t: int) -> None:
        self._last_pose = t

    def on_path(self, t: int) -> None:
        self._last_path = t

    def require_pose(self, t: int) -> None:
        """From now on (the map frozen, trackdrive) a lost SLAM pose is an emergency."""
        self._needs_pose = True
        self._last_pose = self._last_pose if self._last_pose is not None else t

    def finished(self, t: int, standstill: bool) -> AsState:
        if self.state is AsState.DRIVING and standstill:
            self._go(AsState.FINISHED, t, "mission finished")
        return self.state

    def _trip(self, t: int, reason: str) -> None:
        if self.state in (AsState.READY, AsState.DRIVING):
            self._go(AsState.EMERGENCY, t, reason)

    def check(self, t: int) -> AsState:
        """The watchdog at time t."""
        if self.state not in (AsState.READY, AsState.DRIVING):
            return self.state
        p = self.params
        if self._last_state is None or t - self._last_state > p.state_timeout_s * NS:
            self._trip(t, "no state" if self._last_state is None else "state stale")
        for service, beat in self._beats.items():
            if t - beat > p.heartbeat_timeout_s * NS:
                self._trip(t, f"heartbeat of {service} lost")
        if self._needs_pose and (self._last_pose is None or t - self._last_pose > p.pose_timeout_s * NS):
            self._trip(t, "SLAM pose lost")
        if (self.state is AsState.DRIVING and self._last_path is not None
                and t - self._last_path > p.path_timeout_s * NS):
            self._trip(t, "planned path stale")
        return self.state
