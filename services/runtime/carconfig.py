"""The car configuration (deploy/car.toml): loading, validation, and CAD -> body conversion of mountings.

Errors name the key and the problem: ``ConfigError("mounting.gnss1.cad_xyz", "expected 3 numbers")``.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.common.errors import InputError

DEFAULT_PATH = Path(__file__).resolve().parents[2] / "deploy" / "car.toml"
ENV_CONFIG = "FSD_CAR_CONFIG"
ENV_OVERRIDES = "FSD_CONFIG_OVERRIDES"  # JSON object of dotted keys -> values, applied after the file
MOUNTINGS = ("imu", "gnss1", "gnss2", "correvit", "lidar")
# CAD axes expressed in body axes: x rearwards -> -x, y right -> -y, z up -> z.
CAD_TO_BODY = np.diag([-1.0, -1.0, 1.0])


class ConfigError(InputError):
    def __init__(self, key: str, problem: str) -> None:
        super().__init__(f"car config: {key}: {problem}")
        self.key = key
        self.problem = problem


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (sensor axes expressed in the parent frame)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


@dataclass(frozen=True)
class Mounting:
    """A sensor's pose in body: position [m] and rotation (sensor axes in body axes)."""

    name: str
    xyz: np.ndarray
    rotation: np.ndarray

    @property
    def yaw(self) -> float:
        """theta_s of the thesis: the sensor's rotation about body z."""
        return math.atan2(self.rotation[1, 0], self.rotation[0, 0])

    @property
    def xy(self) -> np.ndarray:
        return self.xyz[:2].copy()


_SPEC: dict[str, type | tuple[type, ...]] = {
    "vehicle.mass_kg": float,
    "vehicle.yaw_inertia_kgm2": float,
    "vehicle.wheelbase_m": float,
    "vehicle.track_front_m": float,
    "vehicle.track_rear_m": float,
    "vehicle.wheel_radius_m": float,
    "vehicle.cog_cad_xyz": list,
    "vehicle.ground_cad_z": float,
    "zenoh.connect": list,
}
GNSS_PROFILES = ("rtk", "sbas", "standalone")
# Where each reader's noise and clock figures live: the simulator's truth and the product's assumption apart,
# so that the simulator's guesses never set the filter (and a simulated NEES is not consistent by construction).
SIM_NOISE = "sim.noise"  # imu, gnss, correvit, wheels, steering, brakes, lidar: what the simulator draws from
SIM_CLOCKS = "sim.clocks"  # dcu_*, ouster_*: the simulated devices' clocks
ESTIMATOR_NOISE = "services.estimator.noise"  # imu, gnss, correvit, wheels: what the estimator assumes
# [noise.<sensor>] of older configs -> the product's own section for that sensor (the simulator's: sim.noise.*).
_MOVED_NOISE = {"imu": "services.estimator.noise.imu", "gnss": "services.estimator.noise.gnss",
                "correvit": "services.estimator.noise.correvit", "wheels": "services.estimator.noise.wheels",
                "lidar": "services.lidar.noise"}
_MOVED_CLOCKS = {"ouster_offset_s": "services.lidar.clock.offset_s",
                 "ouster_drift_ppm": "services.lidar.clock.drift_ppm",
                 "ouster_ref_gps_s": "services.lidar.clock.ref_gps_s"}
_POSITIVE = ("vehicle.mass_kg", "vehicle.yaw_inertia_kgm2", "vehicle.wheelbase_m", "vehicle.wheel_radius_m",
             "vehicle.track_front_m", "vehicle.track_rear_m")


class CarConfig:
    def __init__(self, data: dict[str, Any], path: Path | None = None) -> None:
        self.data = data
        self.path = path
        self._validate()
        imu = self._cad_pose("imu")
        self._imu_cad = imu
        self.mountings = {name: self._to_body(name) for name in MOUNTINGS}

    # --- access ---------------------------------------------------------------------------------------------
    def get(self, key: str, typ: type | tuple[type, ...] | None = None, default: Any = ...) -> Any:
        node: Any = self.data
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                if default is not ...:
                    return default
                raise ConfigError(key, "missing")
            node = node[part]
        if typ is not None:
            node = _coerce(key, node, typ)
        return node

    def section(self, key: str) -> dict[str, Any]:
        v = self.get(key, default={})
        if not isinstance(v, dict):
            raise ConfigError(key, "expected a table")
        return v

    def vector(self, key: str, n: int) -> np.ndarray:
        v = self.get(key)
        if not isinstance(v, list) or len(v) != n or not all(_is_num(x) for x in v):
            raise ConfigError(key, f"expected {n} numbers")
        return np.array(v, dtype=float)

    def mounting(self, name: str) -> Mounting:
        if name not in self.mountings:
            raise ConfigError(f"mounting.{name}", "no such mounting")
        return self.mountings[name]

    def cad_to_body(self, cad_xyz: np.ndarray) -> np.ndarray:
        """A point given in CAD -> body coordinates."""
        return CAD_TO_BODY @ (np.asarray(cad_xyz, float) - self._imu_cad[0])

    def resolve_path(self, key: str) -> Path:
        """A path value relative to the config file's folder."""
        p = Path(self.get(key, str))
        base = self.path.parent if self.path else DEFAULT_PATH.parent
        return p if p.is_absolute() else base / p

    # --- validation -----------------------------------------------------------------------------------------
    def _validate(self) -> None:
        _reject_moved_sections(self.data)
        for key, typ in _SPEC.items():
            self.get(key, typ)
        for key in _POSITIVE:
            if self.get(key, float) <= 0:
                raise ConfigError(key, "must be positive")
        self.vector("vehicle.cog_cad_xyz", 3)
        for name in MOUNTINGS:
            self.vector(f"mounting.{name}.cad_xyz", 3)
            self.vector(f"mounting.{name}.cad_rpy_deg", 3)
        for key, value in _walk(self.data):
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(key, "not a finite number")
        for side in (SIM_NOISE, ESTIMATOR_NOISE):  # each side names the profile it models / assumes
            key = f"{side}.gnss.profile"
            if self.get(key, str, "rtk") not in GNSS_PROFILES:
                raise ConfigError(key, f"expected {', '.join(GNSS_PROFILES[:-1])} or {GNSS_PROFILES[-1]}")
        for bus, cfg in self.section("interfaces.can").items():
            for k in ("interface", "channel", "dbc"):
                self.get(f"interfaces.can.{bus}.{k}", str)
            del cfg
        for ep in self.get("zenoh.connect"):
            if not isinstance(ep, str) or "/" not in ep:
                raise ConfigError("zenoh.connect", f"bad endpoint {ep!r}, expected like tcp/127.0.0.1:7447")
        if self.get("runtime.clock", str, "wall") not in ("wall", "sim"):  # services/runtime/clock.py
            raise ConfigError("runtime.clock", f"expected wall or sim, got {self.get('runtime.clock')!r}")
        self.get("runtime.clock_file", str, "")
        if self.get("runtime.congestion", str, "block") not in ("block", "drop"):  # services/runtime/node.py
            raise ConfigError("runtime.congestion", f"expected block or drop, got {self.get('runtime.congestion')!r}")

    def _cad_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        xyz = self.vector(f"mounting.{name}.cad_xyz", 3)
        rpy = np.radians(self.vector(f"mounting.{name}.cad_rpy_deg", 3))
        return xyz, rpy_matrix(*rpy)

    def _to_body(self, name: str) -> Mounting:
        xyz, rot_cad = self._cad_pose(name)
        # A sensor with zero CAD rotation is mounted looking forward (body axes); CAD rotations rotate it.
        rot = CAD_TO_BODY @ rot_cad @ CAD_TO_BODY.T
        return Mounting(name, self.cad_to_body(xyz), rot)


def _reject_moved_sections(data: dict[str, Any]) -> None:
    """Top-level [noise] and [clocks] are gone: name the first key found and where it lives now."""
    for section in ("noise", "clocks"):
        if section not in data:
            continue
        v = data[section]
        key = next((k for k, _ in _walk(v, f"{section}.")), section) if isinstance(v, dict) else section
        rest = key.partition(".")[2]  # e.g. "gnss.profile" of noise.gnss.profile
        if section == "noise":
            sub = rest.partition(".")[0]
            where = (f"the simulator's truth is now {SIM_NOISE}.{rest}" if rest
                     else f"the simulator's truth is [{SIM_NOISE}.*]")
            if sub in _MOVED_NOISE:
                where += f"; the product's own figures for that sensor are in [{_MOVED_NOISE[sub]}]"
            elif not rest:
                where += f"; the product's own are in [{ESTIMATOR_NOISE}.*] and [services.lidar.noise]"
        else:
            where = (f"the simulator's device clock is now {SIM_CLOCKS}.{rest}" if rest
                     else f"the simulator's device clocks are [{SIM_CLOCKS}]")
            if rest in _MOVED_CLOCKS:
                where += f"; the lidar's fixed clock mode reads its own {_MOVED_CLOCKS[rest]}"
        raise ConfigError(key, f"the top-level [{section}] section is gone: {where}")


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _coerce(key: str, v: Any, typ: type | tuple[type, ...]) -> Any:
    if typ is float and _is_num(v):
        return float(v)
    if typ is int and isinstance(v, int) and not isinstance(v, bool):
        return v
    if typ not in (float, int) and isinstance(v, typ):
        return v
    name = typ.__name__ if isinstance(typ, type) else "/".join(t.__name__ for t in typ)
    raise ConfigError(key, f"expected {name}, got {type(v).__name__} {v!r}")


def _walk(d: dict[str, Any], prefix: str = ""):
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            yield from _walk(v, key + ".")
        else:
            yield key, v


def load(path: str | os.PathLike | None = None, overrides: dict[str, Any] | None = None) -> CarConfig:
    """Load the car config (argument, $FSD_CAR_CONFIG, or deploy/car.toml); overrides are dotted keys.

    $FSD_CONFIG_OVERRIDES (JSON) adds overrides; `fsd run` uses it to hand its children run-specific ports and
    paths without writing a second config file."""
    p = Path(path or os.environ.get(ENV_CONFIG) or DEFAULT_PATH)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(str(p), "file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(str(p), f"not valid TOML: {e}") from None
    env = os.environ.get(ENV_OVERRIDES)
    if env:
        try:
            extra = json.loads(env)
        except json.JSONDecodeError as e:
            raise ConfigError(ENV_OVERRIDES, f"not valid JSON: {e}") from None
        if not isinstance(extra, dict):
            raise ConfigError(ENV_OVERRIDES, "expected a JSON object of dotted keys")
        overrides = {**extra, **(overrides or {})}
    for key, value in (overrides or {}).items():
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return CarConfig(data, p)


def parse_set(items: list[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` arguments -> overrides for load(); VALUE is JSON where it parses (numbers, true,
    lists), else a string: `--set sim.noise.gnss.profile=rtk --set sim.errors.enabled=false`."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(item, "expected --set KEY=VALUE, e.g. sim.noise.gnss.profile=rtk")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out
