"""A driven run on a track: driving line + driver + vehicle, stepped at the physics rate.

`Scenario(track).step()` advances one physics step and returns the `TruthSample` at the new time (a live
simulator paces these calls in real time; a fast mode just loops). `run_scenario` yields the t = 0 sample and
then every step until the car rests in the stop zone or `t_max` passes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from services.common.angles import wrap
from services.sim.driver import Driver, DriverParams
from services.sim.racing_line import DrivingLine, SpeedLimits, build_driving_line
from services.sim.track import Track
from services.sim.vehicle import Command, Vehicle, VehicleParams, VehicleState, kinematics_at, state_at_pose

STOPPED_SPEED = 0.05  # [m/s]
Commander = Callable[[int, VehicleState], Command]  # (t_ns, the vehicle's state) -> the demand of this step


@dataclass(frozen=True, slots=True)
class TruthSample:
    """Ground truth at the body origin (IMU) at one physics step."""

    t_ns: int
    x: float
    y: float
    yaw: float  # wrapped to [-pi, pi)
    vx: float  # body frame
    vy: float
    yaw_rate: float
    ax: float  # planar specific force, body frame
    ay: float
    wheel_omega: tuple[float, float, float, float]  # fl, fr, rl, rr [rad/s]
    steer: float  # road-wheel angle [rad]
    brake_pressure_front: float  # [Pa]
    brake_pressure_rear: float
    slip_angle: float  # atan2(vy, vx) at the body origin
    lap: int  # laps completed (timing-line crossings / skidpad circle laps)
    s: float  # progress along the driving line [m]
    done: bool  # at rest inside the stop zone after the last lap


# a car driven by its own driver this far from the driving line has left the track (lanes are 3-5 m wide): the
# run ends there, not at the time limit
OFF_COURSE_M = 10.0


class Scenario:
    """Stepper for one run; `line`, `vehicle` and `driver` are exposed for inspection."""

    def __init__(
        self,
        track: Track,
        laps: int | None = None,
        params: VehicleParams | None = None,
        dt: float = 1e-3,
        limits: SpeedLimits | None = None,
        driver: DriverParams | None = None,
        commander: Commander | None = None,
    ) -> None:
        """`commander(t_ns, state)`: the car's own driver (the stack, services/sim/closed_loop.py) instead of the
        truth driver, which then only keeps the truth's progress along the driving line (laps, s)."""
        if not 0 < dt <= 0.01:
            raise ValueError(f"dt must be in (0, 0.01] s, got {dt}")
        self.track = track
        self.params = params or VehicleParams()
        self.dt = dt
        self.dt_ns = round(dt * 1e9)
        self.line: DrivingLine = build_driving_line(track, laps, limits)
        self.vehicle = Vehicle(self.params, state_at_pose(self.params, *track.start_pose))
        self.driver = Driver(self.line, self.params, driver)
        self.commander = commander
        self.k = 0
        self.command = Command()
        self.done = False
        self.off_course = False  # the own driver took the car OFF_COURSE_M off the line: the run is over

    @property
    def t_ns(self) -> int:
        return self.k * self.dt_ns

    def sample(self) -> TruthSample:
        st, veh = self.vehicle.state, self.vehicle
        (x, y), (vx, vy), (ax, ay) = kinematics_at(st, (0.0, 0.0))
        pf, pr = veh.brake_pressures()
        s = self.driver.s
        return TruthSample(
            self.t_ns,
            x,
            y,
            wrap(st.yaw),
            vx,
            vy,
            st.r,
            ax,
            ay,
            tuple(st.omega),
            st.steer,
            pf,
            pr,
            math.atan2(vy, vx) if math.hypot(vx, vy) > 1e-3 else 0.0,
            self.line.laps_done(s),
            s,
            self.done,
        )

    def step(self) -> TruthSample:
        if self.commander is None:
            self.command = self.driver.command(self.vehicle.state)
        else:
            self.command = self.commander(self.t_ns, self.vehicle.state)
            (x, y), _, _ = kinematics_at(self.vehicle.state, (0.0, 0.0))
            self.driver.locate(x, y)  # the truth's progress only
            self.off_course = self.off_course or self.driver.offset > OFF_COURSE_M
            self.driver.stopping = self.line.laps_done(self.driver.s) >= len(self.line.lap_s)
        self.vehicle.step(self.command, self.dt)
        self.k += 1
        if not self.done and self.driver.stopping:
            st = self.vehicle.state
            (x, y), (vx, vy), _ = kinematics_at(st, (0.0, 0.0))
            self.done = (
                math.hypot(vx, vy) < STOPPED_SPEED
                and self.track.stop_zone.contains(x, y)
                and self.line.laps_done(self.driver.s) >= len(self.line.lap_s)
            )
        return self.sample()


def run_scenario(
    track: Track,
    laps: int | None = None,
    params: VehicleParams | None = None,
    dt: float = 1e-3,
    t_max: float = 600.0,
    **kwargs,
) -> Iterator[TruthSample]:
    """Yield truth from t = 0 until the car is done (that sample included) or `t_max` seconds pass."""
    sc = Scenario(track, laps, params, dt, **kwargs)
    yield sc.sample()
    k_max = round(t_max / dt)
    while sc.k < k_max:
        sample = sc.step()
        yield sample
        if sample.done:
            return
