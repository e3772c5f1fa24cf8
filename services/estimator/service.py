"""The estimator service's builder: settings and sensor geometry from the car config, the core, no sources.

[services.estimator] overrides any EstimatorSettings field by name (e.g. output_rate_hz, history_s,
gnss_std_inflation, wheel_slip_abs_mps, timeouts_s = {imu = 0.02, ...}); the noise defaults come from the
estimator's own assumption about the car's sensors, [services.estimator.noise.imu|gnss|correvit|wheels], never
from the simulator's truth ([sim.noise.*]). The GNSS bias state (gnss_bias_std_m, gnss_bias_tau_s) defaults to
the common error of the profile the car's receiver runs ([services.estimator.noise.gnss] profile):
<profile>_correlated_std_m (or, when absent, the whole <profile>_std_m: the conservative reading), and
correlated_tau_s.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from services.estimator.core import EstimatorCore
from services.estimator.ekf_model import InitialSigmas
from services.estimator.settings import IMU_RATE_HZ, EstimatorSettings, Geometry
from services.runtime.carconfig import GNSS_PROFILES, CarConfig, ConfigError
from services.runtime.config_section import load_section
from services.runtime.core import ServiceCore
from services.runtime.node import Source

G = 9.80665
SECTION = "services.estimator"


def geometry_from_config(config: CarConfig) -> Geometry:
    """Mountings in body; wheel centres from [vehicle] (CAD: front axle x = 0, rear x = wheelbase, y right)."""
    g1, g2 = config.mounting("gnss1").xy, config.mounting("gnss2").xy
    base = g2 - g1
    if float(np.hypot(*base)) < 0.05:
        raise ConfigError("mounting.gnss2.cad_xyz", "the antenna baseline is shorter than 5 cm")
    cv = config.mounting("correvit")
    wb = config.get("vehicle.wheelbase_m", float)
    tf, tr = config.get("vehicle.track_front_m", float), config.get("vehicle.track_rear_m", float)
    z = config.get("vehicle.ground_cad_z", float)
    cad = [(0.0, -tf / 2), (0.0, tf / 2), (wb, -tr / 2), (wb, tr / 2)]  # fl, fr, rl, rr (CAD y points right)
    wheels = tuple(tuple(float(v) for v in config.cad_to_body(np.array([x, y, z]))[:2]) for x, y in cad)
    return Geometry(
        gnss=((float(g1[0]), float(g1[1])), (float(g2[0]), float(g2[1]))),
        heading_angle=math.atan2(base[1], base[0]),
        correvit=(float(cv.xy[0]), float(cv.xy[1])),
        correvit_angle=cv.yaw,
        wheels=wheels,  # type: ignore[arg-type]
        wheel_radius=config.get("vehicle.wheel_radius_m", float),
    )


NOISE = f"{SECTION}.noise"
# the keys of [services.estimator.noise.<sensor>] (units in the names, as the data sheets give them)
NOISE_KEYS = {
    "imu": ("gyro_density_dps_rthz", "gyro_bias_dph", "gyro_bias_walk_dps_rthz", "accel_density_mg_rthz",
            "gyro_scale_std"),
    "gnss": ("profile", "correlated_tau_s", "heading_std_deg",
             *(f"{p}_{k}" for p in GNSS_PROFILES for k in ("std_m", "correlated_std_m"))),
    "correvit": ("speed_rel", "angle_std_deg", "scale_std", "mount_std_deg"),
    "wheels": ("omega_std_radps",),
}


def noise_from_config(config: CarConfig) -> dict[str, Any]:
    """EstimatorSettings' noise fields from [services.estimator.noise.*] (missing keys: the data-sheet defaults)."""
    for sensor, table in config.section(NOISE).items():
        if sensor not in NOISE_KEYS:
            raise ConfigError(f"{NOISE}.{sensor}", f"unknown sensor; known: {', '.join(NOISE_KEYS)}")
        if not isinstance(table, dict):
            raise ConfigError(f"{NOISE}.{sensor}", "expected a table")
        for key in table:
            if key not in NOISE_KEYS[sensor]:
                raise ConfigError(f"{NOISE}.{sensor}.{key}",
                                  f"unknown key; known: {', '.join(sorted(NOISE_KEYS[sensor]))}")

    def n(key: str, default: float) -> float:
        return config.get(f"{NOISE}.{key}", float, default)

    profile = config.get(f"{NOISE}.gnss.profile", str, "standalone")
    gnss_total = n(f"gnss.{profile}_std_m", EstimatorSettings.gnss_bias_std_m)
    return {
        "gnss_bias_std_m": n(f"gnss.{profile}_correlated_std_m", gnss_total),
        "gnss_bias_tau_s": n("gnss.correlated_tau_s", EstimatorSettings.gnss_bias_tau_s),
        "accel_density": n("imu.accel_density_mg_rthz", 0.14) * 1e-3 * G,
        "gyro_sigma": math.radians(n("imu.gyro_density_dps_rthz", 0.0035)) * math.sqrt(IMU_RATE_HZ),
        "q_bg": math.radians(n("imu.gyro_bias_walk_dps_rthz", 0.0005)) ** 2,
        # the gyro's turn-on bias is the bias state's prior ([services.estimator] initial = {bg = ...} overrides)
        "initial": InitialSigmas(bg=math.radians(n("imu.gyro_bias_dph", 5.0)) / 3600.0),
        "heading_std_floor_rad": math.radians(n("gnss.heading_std_deg", 0.3)) * 0.5,
        "correvit_speed_rel": n("correvit.speed_rel", 0.002),
        "correvit_angle_std_rad": math.radians(n("correvit.angle_std_deg", 0.2)),
        "wheel_std_radps": n("wheels.omega_std_radps", 0.05),
        "gyro_scale_std": n("imu.gyro_scale_std", EstimatorSettings.gyro_scale_std),
        "correvit_scale_std": n("correvit.scale_std", EstimatorSettings.correvit_scale_std),
        "correvit_mount_std_rad": math.radians(n("correvit.mount_std_deg",
                                                 math.degrees(EstimatorSettings.correvit_mount_std_rad))),
    }


def settings_from_config(config: CarConfig) -> EstimatorSettings:
    """[services.estimator] and its noise tables only: nothing the simulator draws from. The noise tables give
    the values a key of [services.estimator] itself overrides (the defaults of both: EstimatorSettings)."""
    base = EstimatorSettings(**noise_from_config(config))
    s = load_section(config, SECTION, EstimatorSettings, base=base, skip=("noise",))
    for f in dataclasses.fields(s):  # every number of the section is a size, a rate or a count
        v = getattr(s, f.name)
        if isinstance(v, dict) and not all(x > 0 for x in v.values()):
            raise ConfigError(f"{SECTION}.{f.name}", "expected a table of positive numbers")
        if isinstance(v, int | float) and not isinstance(v, bool) and v < 0:
            raise ConfigError(f"{SECTION}.{f.name}", f"expected a non-negative number, got {v!r}")
    if s.output_delay_s >= s.history_s:
        raise ConfigError(f"{SECTION}.output_delay_s", "must be shorter than history_s")
    if s.gnss_bias and not (s.gnss_bias_std_m > 0.0 and s.gnss_bias_tau_s > 0.0):
        raise ConfigError(f"{SECTION}.gnss_bias_std_m", "the GNSS bias needs a positive sigma and tau")
    return s


def build_core(config: CarConfig, event_log: list | None = None) -> EstimatorCore:
    return EstimatorCore(settings_from_config(config), geometry_from_config(config), event_log)


def build(config: CarConfig) -> tuple[ServiceCore, Sequence[Source]]:
    return build_core(config), ()
