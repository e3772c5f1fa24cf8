"""Planar vehicle dynamics with tyre forces: body (x, y, yaw, vx, vy, r) plus four wheel spin states.

Lateral and longitudinal slip are computed per wheel (front wheels steered, track widths included),
forces from a simplified Pacejka curve with isotropic combined slip, loads with quasi-static longitudinal
and lateral transfer and aero downforce. Each wheel's rotation is integrated implicitly in its tyre-force
slope, the body with semi-implicit Euler, so 1 kHz steps stay stable from standstill up (slip denominators
are floored at `v_low`). Motor controllers limit wheel slip (traction control, ABS) above `slip_control`.
The per-step code is plain Python floats: numpy scalar math would be several times slower.

Dynamics are written at the centre of gravity (CoG); truth for any body-fixed point (the body origin is the
IMU) comes from `kinematics_at`. Brake pressure = axle brake torque / `brake_gain_*` (N m per Pa, per
axle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

G = 9.81
WHEELS = ("fl", "fr", "rl", "rr")


@dataclass(frozen=True)
class VehicleParams:
    """FS-like electric car without driver. Lengths in m, `cog_in_body` = CoG in the body (IMU) frame."""

    mass: float = 230.0
    yaw_inertia: float = 110.0
    wheelbase: float = 1.53
    cog_to_front: float = 0.72
    cog_height: float = 0.28
    track_front: float = 1.22
    track_rear: float = 1.18
    wheel_radius: float = 0.2
    wheel_inertia: float = 0.25  # per wheel incl. its drivetrain share [kg m^2]
    mu: float = 1.8  # peak friction coefficient (FS slicks on dry tarmac)
    tyre_b: float = 10.0  # Pacejka stiffness factor
    tyre_c: float = 1.6  # Pacejka shape factor
    drive_torque_max: float = 450.0  # at the wheels, all driven wheels together [N m]
    drive_split_front: float = 0.0  # 0: rear-wheel drive
    power_max: float = 80e3
    brake_torque_max: float = 1200.0
    brake_split_front: float = 0.65
    brake_gain_front: float = 1.0e-4  # N m per Pa, front axle
    brake_gain_rear: float = 0.8e-4
    steer_max: float = 0.45  # road-wheel angle [rad]
    steer_rate_max: float = 2.5  # [rad/s]
    steer_tau: float = 0.03  # first-order lag of the steering actuator [s]
    torque_tau: float = 0.02  # drive/brake torque lag [s]
    cda: float = 1.2
    cla: float = 2.5
    air_density: float = 1.2
    aero_balance_front: float = 0.45
    rolling_resistance: float = 0.015
    v_low: float = 1.0  # floor of slip denominators [m/s]
    slip_control: float = 0.12  # per-wheel traction control / ABS slip ratio threshold (0: off)
    slip_control_band: float = 0.05  # torque fades to zero over this much extra slip
    cog_in_body: tuple[float, float] = (-0.45, 0.0)
    width: float = 1.4
    front_x: float = 0.9  # body-frame x of the front bumper
    rear_x: float = -1.9

    @property
    def cog_to_rear(self) -> float:
        return self.wheelbase - self.cog_to_front

    def wheel_positions_cog(self) -> list[tuple[float, float]]:
        """Wheel contact points relative to the CoG (x forward, y left): fl, fr, rl, rr."""
        a, b = self.cog_to_front, -self.cog_to_rear
        tf, tr = self.track_front / 2, self.track_rear / 2
        return [(a, tf), (a, -tf), (b, tr), (b, -tr)]

    def cornering_stiffness_axles(self) -> tuple[float, float]:
        """Static linear cornering stiffness of the front and rear axle [N/rad]."""
        k = self.tyre_b * self.tyre_c * self.mu * self.mass * G / self.wheelbase
        return k * self.cog_to_rear, k * self.cog_to_front

    def understeer_gradient(self) -> float:
        """K in delta = L kappa + K a_y [rad per m/s^2] (static, without aero)."""
        cf, cr = self.cornering_stiffness_axles()
        return self.mass / self.wheelbase * (self.cog_to_rear / cf - self.cog_to_front / cr)


@dataclass
class Command:
    """Driver demand: road-wheel steering angle, total drive torque and total brake torque at the wheels."""

    steer: float = 0.0
    drive_torque: float = 0.0
    brake_torque: float = 0.0


@dataclass
class VehicleState:
    """CoG pose in enu and velocity in body axes, wheel spins, actuator states, last accelerations."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    r: float = 0.0
    omega: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    steer: float = 0.0
    drive_torque: float = 0.0
    brake_torque: float = 0.0
    ax: float = 0.0  # inertial acceleration of the CoG in body axes (= planar specific force)
    ay: float = 0.0
    r_dot: float = 0.0
    cog_in_body: tuple[float, float] = (0.0, 0.0)


def kinematics_at(
    state: VehicleState, point_body
) -> tuple[tuple[float, ...], tuple[float, float], tuple[float, float]]:
    """Rigid-body truth at a body-fixed point (body frame, origin = IMU).

    Returns position in enu (2 or 3 values, z = the point's z: flat ground), velocity in body axes and the
    planar specific force in body axes: a_p = dv/dt + r x v + dr/dt x p + r x (r x p).
    """
    px = point_body[0] - state.cog_in_body[0]
    py = point_body[1] - state.cog_in_body[1]
    c, s = math.cos(state.yaw), math.sin(state.yaw)
    pos: tuple[float, ...] = (state.x + c * px - s * py, state.y + s * px + c * py)
    if len(point_body) > 2:
        pos = (*pos, float(point_body[2]))
    r = state.r
    vel = (state.vx - r * py, state.vy + r * px)
    acc = (state.ax - state.r_dot * py - r * r * px, state.ay + state.r_dot * px - r * r * py)
    return pos, vel, acc


def state_at_pose(params: VehicleParams, x: float, y: float, yaw: float, speed: float = 0.0) -> VehicleState:
    """State with the body origin at (x, y, yaw), moving straight ahead at `speed`, wheels rolling freely."""
    cx, cy = params.cog_in_body
    c, s = math.cos(yaw), math.sin(yaw)
    w = speed / params.wheel_radius
    return VehicleState(
        x=x + c * cx - s * cy,
        y=y + s * cx + c * cy,
        yaw=yaw,
        vx=speed,
        omega=[w] * 4,
        cog_in_body=params.cog_in_body,
    )


def _lag(value: float, target: float, dt: float, tau: float) -> float:
    return target if tau <= dt else value + (target - value) * dt / tau


class Vehicle:
    """Integrates a `VehicleState` under `Command`s; `step` advances one time step in place."""

    def __init__(self, params: VehicleParams | None = None, state: VehicleState | None = None) -> None:
        self.p = params or VehicleParams()
        self.state = state or VehicleState(cog_in_body=self.p.cog_in_body)
        self.state.cog_in_body = self.p.cog_in_body
        self._pos = self.p.wheel_positions_cog()
        self.fz = [0.0] * 4
        self.fx = [0.0] * 4
        self.fy = [0.0] * 4

    def brake_pressures(self) -> tuple[float, float]:
        """(front, rear) hydraulic pressure [Pa] that produces the current brake torque."""
        t = self.state.brake_torque
        p = self.p
        return t * p.brake_split_front / p.brake_gain_front, t * (1 - p.brake_split_front) / p.brake_gain_rear

    def step(self, cmd: Command, dt: float) -> VehicleState:
        p, st = self.p, self.state
        # --- actuators
        target = max(-p.steer_max, min(p.steer_max, cmd.steer))
        d = _lag(st.steer, target, dt, p.steer_tau) - st.steer
        lim = p.steer_rate_max * dt
        st.steer += max(-lim, min(lim, d))
        st.drive_torque = _lag(
            st.drive_torque, max(0.0, min(p.drive_torque_max, cmd.drive_torque)), dt, p.torque_tau
        )
        st.brake_torque = _lag(
            st.brake_torque, max(0.0, min(p.brake_torque_max, cmd.brake_torque)), dt, p.torque_tau
        )
        sf = p.drive_split_front
        om = st.omega
        w_drive = abs((om[0] + om[1]) * sf + (om[2] + om[3]) * (1 - sf)) / 2
        t_drive = min(st.drive_torque, p.power_max / max(w_drive, 1e-3))
        td = (t_drive * sf / 2, t_drive * sf / 2, t_drive * (1 - sf) / 2, t_drive * (1 - sf) / 2)
        bf = p.brake_split_front
        tb = (
            st.brake_torque * bf / 2,
            st.brake_torque * bf / 2,
            st.brake_torque * (1 - bf) / 2,
            st.brake_torque * (1 - bf) / 2,
        )

        # --- wheel loads: static + downforce + quasi-static transfer from the last step's accelerations
        vx, vy, r = st.vx, st.vy, st.r
        m, L, h = p.mass, p.wheelbase, p.cog_height
        down = 0.5 * p.air_density * p.cla * vx * vx
        long_t = m * st.ax * h / L
        front = m * G * p.cog_to_rear / L + down * p.aero_balance_front - long_t
        rear = m * G * p.cog_to_front / L + down * (1 - p.aero_balance_front) + long_t
        lat = m * st.ay * h
        lat_f = lat * p.cog_to_rear / L / p.track_front
        lat_r = lat * p.cog_to_front / L / p.track_rear
        fz = self.fz
        fz[0], fz[1] = max(front / 2 - lat_f, 10.0), max(front / 2 + lat_f, 10.0)
        fz[2], fz[3] = max(rear / 2 - lat_r, 10.0), max(rear / 2 + lat_r, 10.0)

        # --- tyres
        cd, sd = math.cos(st.steer), math.sin(st.steer)
        R, inertia, B, C = p.wheel_radius, p.wheel_inertia, p.tyre_b, p.tyre_c
        rr_torque = p.rolling_resistance * R
        sc, band = p.slip_control, p.slip_control_band
        fxb = fyb = mz = 0.0
        for i in range(4):
            xi, yi = self._pos[i]
            vxw = vx - r * yi
            vyw = vy + r * xi
            if i < 2:
                vl = vxw * cd + vyw * sd
                vt = -vxw * sd + vyw * cd
            else:
                vl, vt = vxw, vyw
            den = abs(vl)
            if den < p.v_low:
                den = p.v_low
            w = om[i]
            sx = (w * R - vl) / den
            sy = -vt / den
            s = math.hypot(sx, sy)
            D = p.mu * fz[i]
            if s > 1e-12:
                bs = B * s
                at = math.atan(bs)
                f = D * math.sin(C * at)
                fx, fy = f * sx / s, f * sy / s
                slope = D * C * B * math.cos(C * at) / (1.0 + bs * bs)
            else:
                fx = fy = 0.0
                slope = D * C * B
            if slope < 0.0:
                slope = 0.0
            # motor controller traction control and ABS: fade torque once the slip ratio passes the threshold
            t_drive_i, t_brake_i = td[i], tb[i]
            if sc > 0.0:
                if sx > sc:
                    t_drive_i *= max(0.0, 1.0 - (sx - sc) / band)
                elif sx < -sc:
                    t_brake_i *= max(0.0, 1.0 - (-sx - sc) / band)
            # implicit wheel spin update (linearised in the tyre force), then brake + rolling resistance
            i_eff = inertia + dt * R * R * slope / den
            w_free = w + dt * (t_drive_i - R * fx) / i_eff
            imp = dt * (t_brake_i + rr_torque * fz[i]) / i_eff
            om[i] = w_free - imp if w_free > imp else (w_free + imp if w_free < -imp else 0.0)
            self.fx[i], self.fy[i] = fx, fy
            if i < 2:
                fbx, fby = fx * cd - fy * sd, fx * sd + fy * cd
            else:
                fbx, fby = fx, fy
            fxb += fbx
            fyb += fby
            mz += xi * fby - yi * fbx

        fxb -= 0.5 * p.air_density * p.cda * vx * abs(vx)
        st.ax, st.ay, st.r_dot = fxb / m, fyb / m, mz / p.yaw_inertia
        # --- body: explicit velocities, then the pose by the trapezoid rule over the step, so that the pose at
        # the step's end is the integral of the velocities the sensors see (interpolated linearly in between);
        # a semi-implicit pose update would run half a step ahead of the gyro and the Correvit
        st.vx = vx + dt * (st.ax + r * vy)
        st.vy = vy + dt * (st.ay - r * vx)
        st.r = r + dt * st.r_dot
        yaw0 = st.yaw
        st.yaw += dt * 0.5 * (r + st.r)
        ym = 0.5 * (yaw0 + st.yaw)
        vxm, vym = 0.5 * (vx + st.vx), 0.5 * (vy + st.vy)
        c, s = math.cos(ym), math.sin(ym)
        st.x += dt * (vxm * c - vym * s)
        st.y += dt * (vxm * s + vym * c)
        return st
