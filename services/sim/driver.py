"""Path follower and speed controller for the simulated car.

Steering: pure pursuit from the rear axle towards a point a speed-dependent distance ahead on the driving
line, plus the steady-state slip-angle feed-forward (inverse tyre curve at the demanded lateral
acceleration) and a small cross-track term. Speed: the profile's acceleration as feed-forward plus a
proportional term, turned into drive or brake torque; close to the stop point the brakes are held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.sim.racing_line import DrivingLine
from services.sim.vehicle import Command, G, VehicleParams, VehicleState, kinematics_at


@dataclass(frozen=True)
class DriverParams:
    lookahead_min: float = 3.0  # [m]
    lookahead_time: float = 0.18  # look-ahead grows with speed [s]
    lookahead_max: float = 10.0
    speed_gain: float = 2.5  # [1/s]
    speed_preview: float = 0.15  # profile read this far ahead [s]
    creep_speed: float = 1.5  # minimum demanded speed until the stop point [m/s]
    hold_brake: float = 500.0  # brake torque when stopping / stopped [N m]
    search_window: int = 16  # path samples searched ahead per step
    cross_track_gain: float = 0.05  # [rad/m]


class Driver:
    """Follows a `DrivingLine`; `command(state)` returns the next `Command` and updates the progress `s`."""

    def __init__(self, line: DrivingLine, params: VehicleParams, dp: DriverParams | None = None) -> None:
        self.line, self.p, self.dp = line, params, dp or DriverParams()
        self._x, self._y = line.x.tolist(), line.y.tolist()
        self._v, self._a = line.speed.tolist(), line.accel.tolist()
        self._h = line.heading.tolist()
        self.i = 0
        self.offset = 0.0  # [m] the car's distance to the line at the last locate
        self.stopping = False

    @property
    def s(self) -> float:
        return self.i * self.line.ds

    def _inverse_slip(self, f: float) -> float:
        """Slip angle at which the tyre curve delivers the fraction `f` of its peak force."""
        return math.tan(math.asin(min(0.98, f)) / self.p.tyre_c) / self.p.tyre_b

    def _slip_feedforward(self, v: float, ay: float) -> float:
        """Steady-state slip angle front minus rear at lateral acceleration `ay` (inverse tyre curve)."""
        p = self.p
        lf, lr, L = p.cog_to_front, p.cog_to_rear, p.wheelbase
        down = 0.5 * p.air_density * p.cla * v * v
        fz_f = p.mass * G * lr / L + down * p.aero_balance_front
        fz_r = p.mass * G * lf / L + down * (1 - p.aero_balance_front)
        a_f = self._inverse_slip(abs(ay) * p.mass * lr / L / (p.mu * fz_f))
        a_r = self._inverse_slip(abs(ay) * p.mass * lf / L / (p.mu * fz_r))
        return math.copysign(a_f - a_r, ay)

    def locate(self, x: float, y: float) -> int:
        """Advance the progress index to the nearest line sample (searching forward only)."""
        xs, ys, n, w = self._x, self._y, len(self._x), self.dp.search_window
        while True:
            best, best_d = self.i, math.inf
            for j in range(self.i, min(n, self.i + w)):
                d = (xs[j] - x) ** 2 + (ys[j] - y) ** 2
                if d < best_d:
                    best, best_d = j, d
            moved = best - self.i
            self.i = best
            if moved < w - 1 or best >= n - 1:
                self.offset = math.sqrt(best_d)  # [m] the car's distance to that sample
                return best

    def command(self, st: VehicleState) -> Command:
        p, dp, line = self.p, self.dp, self.line
        (ox, oy), (vx, _), _ = kinematics_at(st, (0.0, 0.0))
        i = self.locate(ox, oy)
        n = len(self._x)
        c, s = math.cos(st.yaw), math.sin(st.yaw)
        # rear axle position in enu
        rx = st.x - c * p.cog_to_rear
        ry = st.y - s * p.cog_to_rear
        ld = min(dp.lookahead_max, max(dp.lookahead_min, dp.lookahead_min + dp.lookahead_time * vx))
        j = min(n - 1, i + round(ld / line.ds))
        dx, dy = self._x[j] - rx, self._y[j] - ry
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        kappa = 2.0 * ly / max(lx * lx + ly * ly, 1e-6)
        steer = math.atan(p.wheelbase * kappa) + self._slip_feedforward(vx, vx * vx * kappa)
        # cross-track term on top of pure pursuit (left of the line: steer right)
        h = self._h[i]
        e = -(ox - self._x[i]) * math.sin(h) + (oy - self._y[i]) * math.cos(h)
        steer -= dp.cross_track_gain * e

        s_here = i * line.ds
        if self.stopping or s_here >= line.s_stop - 0.5:
            self.stopping = True
            return Command(steer, 0.0, dp.hold_brake)
        k = min(n - 1, i + round(max(vx, 0.0) * dp.speed_preview / line.ds))
        v_ref = max(self._v[k], dp.creep_speed)
        a_cmd = self._a[k] + dp.speed_gain * (v_ref - vx)
        force = (
            p.mass * a_cmd + 0.5 * p.air_density * p.cda * vx * abs(vx) + p.rolling_resistance * p.mass * G
        )
        torque = force * p.wheel_radius
        if torque >= 0:
            return Command(steer, torque, 0.0)
        return Command(steer, 0.0, -torque)
