"""Vehicle dynamics: steady cornering, wheel slip under traction and braking, standstill, rigid-body truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.vehicle import Command, Vehicle, VehicleParams, kinematics_at, state_at_pose

DT = 1e-3


def _hold_speed(v: Vehicle, target: float, steer: float, seconds: float, record: bool = False):
    out = []
    for _ in range(round(seconds / DT)):
        err = target - v.state.vx
        torque = 60.0 + 400.0 * err
        v.step(Command(steer, max(torque, 0.0), max(-torque, 0.0)), DT)
        if record:
            out.append((v.state.x, v.state.y, v.state.vx, v.state.vy, v.state.r, v.state.ay, v.state.ax))
    return np.array(out) if record else None


def test_steady_state_cornering_lateral_acceleration():
    v = Vehicle(state=state_at_pose(VehicleParams(), 0.0, 0.0, 0.0, speed=10.0))
    _hold_speed(v, 10.0, 0.12, 6.0)
    rec = _hold_speed(v, 10.0, 0.12, 3.0, record=True)
    x, y = rec[:, 0], rec[:, 1]
    # radius of the CoG path from a circle fit
    a = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    (cx, cy, c), *_ = np.linalg.lstsq(a, x**2 + y**2, rcond=None)
    radius = math.sqrt(c + cx**2 + cy**2)
    speed = np.hypot(rec[:, 2], rec[:, 3]).mean()
    ay = rec[:, 5].mean()
    assert 6.0 < speed**2 / radius < 14.0  # a real corner, 0.6-1.4 g
    assert ay == pytest.approx(speed**2 / radius, rel=0.02)
    assert rec[:, 4].mean() == pytest.approx(speed / radius, rel=0.02)
    assert np.std(rec[:, 5]) < 0.05  # steady


def test_wheels_faster_than_ground_under_traction_slower_under_braking():
    p = VehicleParams()
    v = Vehicle(p, state_at_pose(p, 0.0, 0.0, 0.0, speed=8.0))
    for _ in range(300):
        v.step(Command(0.0, 400.0, 0.0), DT)
    ground = v.state.vx
    rear = [w * p.wheel_radius for w in v.state.omega[2:]]
    front = [w * p.wheel_radius for w in v.state.omega[:2]]
    assert all(r > ground * 1.01 for r in rear)  # driven wheels slip forwards
    assert all(
        f == pytest.approx(ground, rel=0.005) for f in front
    )  # undriven roll (rolling resistance only)
    assert v.state.ax > 5.0
    for _ in range(300):
        v.step(Command(0.0, 0.0, 900.0), DT)
    ground = v.state.vx
    assert all(w * p.wheel_radius < ground * 0.99 for w in v.state.omega)
    assert v.state.ax < -8.0
    pf, pr = v.brake_pressures()
    assert pf == pytest.approx(900.0 * p.brake_split_front / p.brake_gain_front, rel=1e-6)
    assert pr == pytest.approx(900.0 * (1 - p.brake_split_front) / p.brake_gain_rear, rel=1e-6)


def test_standstill_is_stable():
    p = VehicleParams()
    v = Vehicle(p, state_at_pose(p, 3.0, 4.0, 1.0))
    for _ in range(3000):
        v.step(Command(0.2, 0.0, 0.0), DT)
    st = v.state
    assert (st.vx, st.vy, st.r) == (0.0, 0.0, 0.0) and st.omega == [0.0] * 4
    # rolling slowly with brakes held: comes to rest without reversing and stays there
    v = Vehicle(p, state_at_pose(p, 0.0, 0.0, 0.0, speed=0.5))
    v.state.vy, v.state.r = 0.05, 0.05
    speeds = []
    for _ in range(3000):
        v.step(Command(0.0, 0.0, 400.0), DT)
        speeds.append(v.state.vx)
    assert min(speeds) >= -1e-9
    assert abs(v.state.vx) < 1e-6 and abs(v.state.vy) < 1e-6 and abs(v.state.r) < 1e-6
    assert v.state.omega == [0.0] * 4
    # drive torque below the held brake torque does not move the car
    for _ in range(1000):
        v.step(Command(0.0, 100.0, 400.0), DT)
    assert abs(v.state.vx) < 1e-6


def test_kinematics_at_matches_numerical_derivatives():
    p = VehicleParams()
    v = Vehicle(p, state_at_pose(p, 0.0, 0.0, 0.3, speed=9.0))
    point = (0.8, 0.3, 0.5)
    pos, vel, acc, yaw = [], [], [], []
    for k in range(4000):
        steer = 0.15 * math.sin(k * DT * 2.0)
        v.step(Command(steer, 120.0, 0.0), DT)
        pp, vv, aa = kinematics_at(v.state, point)
        pos.append(pp)
        vel.append(vv)
        acc.append(aa)
        yaw.append(v.state.yaw)
    pos, vel, acc, yaw = map(np.asarray, (pos, vel, acc, yaw))
    assert pos.shape[1] == 3 and np.all(pos[:, 2] == 0.5)
    # velocity of the point in enu from finite differences, rotated into the body frame
    d = (pos[2:, :2] - pos[:-2, :2]) / (2 * DT)
    c, s = np.cos(yaw[1:-1]), np.sin(yaw[1:-1])
    vb = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    assert np.abs(vb - vel[1:-1]).max() < 0.02
    a = (pos[2:, :2] - 2 * pos[1:-1, :2] + pos[:-2, :2]) / DT**2
    ab = np.column_stack([c * a[:, 0] + s * a[:, 1], -s * a[:, 0] + c * a[:, 1]])
    err = np.abs(ab - acc[1:-1])[100:]  # skip the start transient
    assert np.median(err) < 0.1 and np.abs(acc).max() > 3.0
    # body origin is not the CoG: at the CoG the formula gives the state's own values
    _, v_cog, a_cog = kinematics_at(v.state, p.cog_in_body)
    assert v_cog == pytest.approx((v.state.vx, v.state.vy)) and a_cog == pytest.approx(
        (v.state.ax, v.state.ay)
    )
