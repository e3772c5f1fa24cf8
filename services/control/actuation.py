"""An acceleration and a steering angle -> the DV_* requests of deploy/dbc/vehicle.dbc, from the product's own
model of the car ([services.control]; never the simulator's parameters): the force the acceleration takes
(mass, drag, rolling resistance) at the wheels as torque, positive as a throttle share of the drive's maximum
(DV_Throttle_Req, %), negative as the front circuit's brake pressure (DV_Brake_Req, bar), and the road-wheel
angle in degrees (DV_Steer_AngleReq)."""

from __future__ import annotations

import math
from dataclasses import dataclass

G = 9.80665


@dataclass(frozen=True, slots=True)
class CarModel:
    mass: float = 230.0  # [kg] with the driverless kit
    wheel_radius: float = 0.2  # [m]
    drive_torque_max: float = 450.0  # [N m] at the wheels, all driven wheels
    brake_gain_front: float = 1.0e-4  # [N m per Pa] front axle
    brake_split_front: float = 0.65  # share of the brake torque on the front axle
    cda: float = 1.2  # [m^2]
    air_density: float = 1.2  # [kg/m^3]
    rolling_resistance: float = 0.015
    steer_limit_deg: float = 25.0  # inside the DBC's +-30 deg
    brake_max_bar: float = 80.0  # inside the DBC's 150 bar


def dv_requests(car: CarModel, steer: float, accel: float, vx: float) -> dict[str, dict[str, float]]:
    """DBC message name -> its request signal, for one control cycle."""
    force = car.mass * accel + 0.5 * car.air_density * car.cda * vx * abs(vx) + car.rolling_resistance * car.mass * G
    torque = force * car.wheel_radius
    throttle = min(100.0, max(0.0, 100.0 * torque / car.drive_torque_max))
    brake_pa = max(0.0, -torque) * car.brake_split_front / car.brake_gain_front
    brake = min(car.brake_max_bar, brake_pa / 1e5)
    angle = max(-car.steer_limit_deg, min(car.steer_limit_deg, math.degrees(steer)))
    return {
        "DV_Steer": {"DV_Steer_AngleReq": round(angle, 2)},
        "DV_Throttle": {"DV_Throttle_Req": round(throttle, 2)},
        "DV_Brake": {"DV_Brake_Req": round(brake, 2)},
    }


def emergency_requests(car: CarModel) -> dict[str, dict[str, float]]:
    """No throttle, the brake at its maximum, the wheels straight."""
    return {"DV_Steer": {"DV_Steer_AngleReq": 0.0}, "DV_Throttle": {"DV_Throttle_Req": 0.0},
            "DV_Brake": {"DV_Brake_Req": car.brake_max_bar}}
