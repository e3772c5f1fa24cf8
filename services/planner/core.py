"""The planner's core: the SLAM map and the car's place on it in, the path to drive and its speed out.

Inputs: fsd/state (the estimator; its odometry carries SLAM's pose forward), fsd/slam/pose, fsd/slam/map.
Every `plan_period_s` of state time it builds the midline through the map's coloured cones from the car
(`boundaries.py`), resamples it at 1 m and gives it the speed profile of the car's limits (`speed_profile.py`),
published on fsd/planner/path. Acceleration and skidpad follow the rule book's layouts fitted to the cones seen
instead (`acceleration.py`, `skidpad.py`). It counts the timing-line crossings itself (the car passing within
`crossing_m` of the centre of a pair of big orange cones); after the mission's laps the path ends `stop_after_m`
past the line (`finishing`), where the speed profile brings the car to rest. Pure: the same inputs give the same paths.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np

from schemas import Header, Message, keys
from schemas import messages as m
from schemas.enums import ConeColour
from services.common.localise import MapLocaliser
from services.planner.acceleration import LENGTH_M, Straight, blocked_at, fit_straight
from services.planner.boundaries import midline, resample
from services.planner.skidpad import Skidpad, fit_frame
from services.planner.speed_profile import SpeedLimits, speed_profile
from services.runtime.core import Output, ServiceCore

MISSIONS = ("acceleration", "skidpad", "autocross", "trackdrive")
REFIT_UNTIL_M = 3.0  # skidpad: the layout is refitted to the cones until the car is this close to the crossing


@dataclass(frozen=True, slots=True)
class PlannerSettings:
    """[services.planner]: the mission, and the car's limits (the product's own numbers)."""

    mission: str = "autocross"
    laps: int = 1  # timing-line laps of the mission (trackdrive: 10)
    plan_period_s: float = 0.1
    stop_after_m: float = 18.0
    crossing_m: float = 3.0
    a_lat: float = 15.0
    a_accel: float = 8.0
    a_brake: float = 12.0
    v_max: float = 20.0
    horizon_m: float = 40.0  # skidpad: how much of the figure eight each path carries
    acceleration_stop_m: float = 70.0  # acceleration: the path ends this far past the finish line, in the stop area
    acceleration_v_max: float = 35.0  # [m/s] acceleration: the straight's speed cap instead of v_max

    def __post_init__(self) -> None:
        if self.mission not in MISSIONS:
            raise ValueError(f"mission: {self.mission!r} is none of {', '.join(MISSIONS)}")
        if self.laps < 1 or self.plan_period_s <= 0:
            raise ValueError("laps >= 1 and plan_period_s > 0")

    @property
    def limits(self) -> SpeedLimits:
        return SpeedLimits(self.a_lat, self.a_accel, self.a_brake, self.v_max)

    @property
    def crossings_needed(self) -> int:
        """The start line and each lap's (acceleration: start and finish)."""
        return 2 if self.mission == "acceleration" else self.laps + 1


class PlannerCore(ServiceCore):
    name = "planner"

    def __init__(self, settings: PlannerSettings | None = None) -> None:
        super().__init__()
        self.settings = settings or PlannerSettings()
        self.localiser = MapLocaliser()
        self.cones = (np.zeros((0, 2)), np.zeros(0, np.uint8))
        self._lines: list[np.ndarray] = []
        self._next_plan: int | None = None
        self.crossings = 0
        self._near_line = False
        self.finish_xy: np.ndarray | None = None
        self.skidpad: Skidpad | None = None
        self.straight: Straight | None = None  # acceleration: the rule book's straight once its start is seen
        self.on(keys.STATE, self._on_state)
        self.on(keys.SLAM_POSE, self._on_pose)
        self.on(keys.SLAM_MAP, self._on_map)

    def _on_map(self, key: str, msg: Message) -> Sequence[Output]:
        msg = cast(m.ConeMap, msg)  # the schema's type of the key
        self.cones = (np.asarray(msg.xy, float).reshape(-1, 2), np.asarray(msg.colour))
        self._lines = timing_lines(*self.cones)
        return ()

    def _on_pose(self, key: str, msg: Message) -> Sequence[Output]:
        msg = cast(m.Pose2D, msg)
        self.localiser.add_slam_pose(msg.header.stamp, msg.pose)
        return ()

    def _on_state(self, key: str, msg: Message) -> Sequence[Output]:
        msg = cast(m.VehicleState, msg)
        stamp = msg.header.stamp
        self.localiser.add_state(stamp, msg.x)
        pose = self.localiser.pose_at(stamp)
        if pose is None:
            return ()
        skidpad = self.settings.mission == "skidpad"
        if self.straight is not None:
            self._count_straight(pose)
        elif not skidpad:
            self._count_laps(pose)
        if self._next_plan is not None and stamp < self._next_plan:
            return ()
        self._next_plan = stamp + round(self.settings.plan_period_s * 1e9)
        vx = float(msg.x[3])
        if skidpad:
            path = self.plan_skidpad(pose, vx)
        elif self.settings.mission == "acceleration":
            path = self.plan_acceleration(pose, vx)
        else:
            path = self.plan(pose, vx)
        if path is None:
            return ()
        xy, speed = path
        out = m.PlannedPath(header=Header(stamp, 0, "enu"), xy=xy, speed=speed, closed=False,
                            crossings=self.crossings, finishing=self.finishing)
        return [(keys.PLANNED_PATH.key(), out)]

    @property
    def finishing(self) -> bool:
        """The mission's laps are done: the path now ends at the stop."""
        return self.skidpad.finishing if self.skidpad is not None else self.finish_xy is not None

    def _count_laps(self, pose: np.ndarray) -> None:
        s = self.settings
        near = next((c for c in self._lines if math.hypot(c[0] - pose[0], c[1] - pose[1]) < s.crossing_m), None)
        if near is not None and not self._near_line:
            self.crossings += 1
            if self.crossings >= s.crossings_needed and self.finish_xy is None:
                self.finish_xy = near
        self._near_line = near is not None

    def _count_straight(self, pose: np.ndarray) -> None:
        """Acceleration: the start and finish lines are where the rule book puts them on the fitted straight,
        crossed when the car passes them (at 33 m/s the finish line's cones reach the 1 Hz map too late to be
        counted as a timing line; missing it, the car would never finish)."""
        st = self.straight
        assert st is not None
        along = float(st.along(np.asarray(pose[:2], float)[None, :])[0])
        self.crossings = max(self.crossings, int(along > 0.0) + int(along > LENGTH_M))
        if self.crossings >= self.settings.crossings_needed and self.finish_xy is None:
            self.finish_xy = np.array([st.x, st.y]) + LENGTH_M * st.direction

    def plan(self, pose: np.ndarray, vx: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The path from the car at `pose` through the cones known, and its speed profile."""
        x, y, yaw = (float(v) for v in pose)
        mid = midline(*self.cones, np.array([x, y]), yaw)
        if len(mid) < 2:
            return None
        path = resample(np.vstack([[x, y], mid]))
        if self.finish_xy is not None:  # stop stop_after_m past the line
            s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
            past = float(np.hypot(*(self.finish_xy - (x, y))))
            path = path[s <= max(self.settings.stop_after_m - past, 1.0)]
            if len(path) < 2:
                path = np.vstack([[x, y], [x + math.cos(yaw), y + math.sin(yaw)]])
        return path, speed_profile(path, False, self.settings.limits, v_start=max(vx, 0.0))

    def plan_acceleration(self, pose: np.ndarray, vx: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Acceleration: the rule book's straight (acceleration.py) from the start line along the lane's cones,
        to `acceleration_stop_m` past the finish line; the midline until the start line is seen."""
        car = np.asarray(pose[:2], float)
        old = self.straight
        st = fit_straight(*self.cones, car, float(pose[2]), None if old is None else np.array([old.x, old.y]))
        if st is None:
            return self.plan(pose, vx)
        self.straight = st
        s = self.settings
        path = st.path(car, s.acceleration_stop_m, blocked_at(st, self.cones[0]))
        if len(path) < 2:
            path = np.vstack([car, car + st.direction])
        limits = SpeedLimits(s.a_lat, s.a_accel, s.a_brake, s.acceleration_v_max)
        return path, speed_profile(path, False, limits, v_start=max(vx, 0.0))

    def plan_skidpad(self, pose: np.ndarray, vx: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Skidpad: the rule book's figure eight (skidpad.py), fitted to the cones until the car reaches the
        crossing (from the car's place on each refit), then kept; the path is the next `horizon_m` of it from the
        car's progress."""
        car = np.asarray(pose[:2], float)
        sp = self.skidpad
        if sp is None or sp.entry_m - sp.s[sp.i] > REFIT_UNTIL_M:
            frame = fit_frame(*self.cones, car)
            if frame is None:
                return None if sp is None else self._skidpad_path(sp, car, pose, vx)
            sp = self.skidpad = Skidpad(frame, car, self.settings.stop_after_m)
        return self._skidpad_path(sp, car, pose, vx)

    def _skidpad_path(self, sp: Skidpad, car: np.ndarray, pose: np.ndarray, vx: float
                      ) -> tuple[np.ndarray, np.ndarray]:
        sp.advance(car)
        self.crossings = sp.crossings
        path = sp.ahead(self.settings.horizon_m)
        if len(path) < 2:
            path = np.vstack([car, car + np.array([math.cos(pose[2]), math.sin(pose[2])])])
        return path, speed_profile(path, False, self.settings.limits, v_start=max(vx, 0.0))


def timing_lines(xy: np.ndarray, colour: np.ndarray) -> list[np.ndarray]:
    """Centres of the groups of big orange cones (the timing lines), cones within 6 m of a group's first."""
    groups: list[list[np.ndarray]] = []
    for c in xy[colour == ConeColour.BIG_ORANGE]:
        for g in groups:
            if np.hypot(*(g[0] - c)) < 6.0:
                g.append(c)
                break
        else:
            groups.append([c])
    return [np.mean(g, axis=0) for g in groups]
