"""The synthetic drive as a recording of schema messages (what the ins/gateway services and the simulator
publish), with truth, the simulator's origin and p_ref, so that the estimator core and `fsd eval` can run."""

from __future__ import annotations

import math

import numpy as np

from schemas import encode, keys
from schemas.codec import Header
from schemas.enums import GnssFixType
from schemas.messages import (
    EnuReference,
    GnssFix,
    Heading,
    Imu,
    InsSolution,
    OpticalVelocity,
    SteeringAngle,
    TruthState,
    WheelSpeeds,
)
from services.bench.estimator_drive import (
    ANTENNAS,
    CORREVIT,
    GRID_NS,
    HEADING,
    T0_NS,
    WHEEL_POS,
    WHEEL_RADIUS,
    Drive,
    DriveSpec,
)
from services.common.geodesy import EnuFrame
from services.common.record import Record
from services.estimator.ekf_model import InitialSigmas
from services.estimator.settings import EstimatorSettings, Geometry

ORIGIN = (math.radians(48.137), math.radians(11.575), 520.0)  # p_ref = the simulator's origin here
TRUTH_EVERY = 16  # truth at 500 Hz
INS_EVERY = 20  # the device's INS solution at 400 Hz
INS_YAW_ERR = math.radians(0.5)  # constant yaw error of the simulated device solution
GEOMETRY = Geometry(
    gnss=(ANTENNAS[0].p, ANTENNAS[1].p),
    heading_angle=HEADING.angle,
    correvit=CORREVIT.p,
    correvit_angle=CORREVIT.angle,
    wheels=tuple(WHEEL_POS.values()),
    wheel_radius=WHEEL_RADIUS,
)


def settings_for(spec: DriveSpec, **kw: object) -> EstimatorSettings:
    """Estimator settings consistent with the generator's noise (cf. estimator_drive.filter_config)."""
    base: dict[str, object] = dict(
        accel_density=spec.accel_sigma * math.sqrt(1 / 800), q_v=1e-6, q_r=0.1, q_bg=1e-8,
        gyro_sigma=spec.gyro_sigma, initial=InitialSigmas(p=0.1, theta=0.02, v=12.0, r=0.05, bg=0.03),
        gnss_std_floor_m=1e-3, heading_std_floor_rad=1e-4, correvit_speed_rel=0.0, correvit_angle_std_rad=0.0,
        correvit_std_floor_mps=spec.correvit_sigma, wheel_std_radps=spec.wheel_sigma,
        wheel_model_std_mps=0.0, wheel_slip_tau_s=0.0,
        gyro_bias=spec.gyro_bias != 0.0, gnss_bias=False,  # the generator's GNSS errors are white
    )
    base.update(kw)
    return EstimatorSettings(**base)  # type: ignore[arg-type]


def _rec(key: str, msg, stamp: int, log_time: int | None = None) -> Record:
    msg.header = Header(stamp=stamp)
    return Record(key, encode(msg, key), stamp, stamp if log_time is None else log_time)


def to_records(drive: Drive, truth: bool = True, ins: bool = True) -> list[Record]:
    """Records in measurement-time order (log_time = stamp)."""
    frame = EnuFrame(*ORIGIN)
    ref = EnuReference(lat=ORIGIN[0], lon=ORIGIN[1], alt=ORIGIN[2], ecef=frame.origin_ecef.copy())
    first = drive.events[0][1]
    out: list[Record] = [_rec(keys.ENU_REF.key(), ref, first)]
    if truth:
        out.append(_rec(keys.TRUTH_ORIGIN.key(), EnuReference(lat=ref.lat, lon=ref.lon, alt=ref.alt,
                                                             ecef=ref.ecef.copy()), first))
    wheels: dict[int, list[float]] = {}
    steer: dict[int, float] = {}
    for e in drive.events:
        kind, stamp = e[0], e[1]
        if kind == "imu":
            m = Imu(accel=np.array([e[2][0], e[2][1], 9.81]), gyro=np.array([0.0, 0.0, e[3]]),
                    mag=np.full(3, np.nan), temperature=30.0)
            out.append(_rec(keys.IMU.key(), m, stamp))
        elif kind == "gnss":
            ant = 1 if e[4].name == ANTENNAS[0].name else 2
            sig = math.sqrt(e[3])
            lla = frame.to_lla(e[2][0], e[2][1], 0.0)
            m = GnssFix(antenna=ant, lat=float(lla[0]), lon=float(lla[1]), alt=float(lla[2]),
                        enu=np.array([e[2][0], e[2][1], 0.0]), pos_std=np.array([sig, sig, 2 * sig]),
                        vel_ned=np.zeros(3), fix=GnssFixType.RTK_FIXED, num_sats=14)
            out.append(_rec(keys.GNSS_FIX.key(antenna=ant), m, stamp))
        elif kind == "heading":
            out.append(_rec(keys.HEADING.key(), Heading(heading=float(e[2][0]), std=math.sqrt(e[3])), stamp))
        elif kind == "correvit":
            vx, vy = float(e[2][0]), float(e[2][1])
            m = OpticalVelocity(vx=vx, vy=vy, speed=math.hypot(vx, vy), angle=math.atan2(vy, vx))
            out.append(_rec(keys.CORREVIT.key(), m, stamp))
        elif kind == "wheel":
            wheels.setdefault(stamp, []).append(float(e[2][0]))
            if e[4].p[0] > 0:
                steer[stamp] = e[4].angle
            if len(wheels[stamp]) == 4:
                out.append(_rec(keys.STEERING.key(), SteeringAngle(angle=steer[stamp]), stamp))
                out.append(_rec(keys.WHEELS.key(), WheelSpeeds(omega=np.array(wheels.pop(stamp))), stamp))
    if truth:
        out.extend(truth_records(drive))
    if ins:
        out.extend(ins_records(drive))
    out.sort(key=lambda r: r.stamp)
    return out


def truth_records(drive: Drive) -> list[Record]:
    out = []
    for i in range(0, len(drive.t), TRUTH_EVERY):
        x = drive.truth[i]
        m = TruthState(pose=x[:3].copy(), vel=x[3:5].copy(), yaw_rate=float(x[5]), accel=np.zeros(2),
                       wheel_omega=np.zeros(4), steering=0.0, brakes=np.zeros(2),
                       slip_angle=math.atan2(x[4], x[3]), lap=0)
        out.append(_rec(keys.TRUTH_STATE.key(), m, T0_NS + i * GRID_NS))
    return out


def ins_records(drive: Drive) -> list[Record]:
    """The device's solution: truth with a constant yaw error and a 0.1 m east offset, VectorNav yaw."""
    out = []
    for i in range(0, len(drive.t), INS_EVERY):
        px, py, th, vx, vy, _ = drive.truth[i]
        yaw = th + INS_YAW_ERR
        c, s = math.cos(th), math.sin(th)
        ve, vn = c * vx - s * vy, s * vx + c * vy
        m = InsSolution(lat=0.0, lon=0.0, alt=0.0, enu=np.array([px + 0.1, py, 0.0]),
                        ypr=np.array([math.pi / 2 - yaw, 0.0, 0.0]), vel_ned=np.array([vn, ve, 0.0]),
                        status=2, pos_u=0.1, vel_u=0.05)
        out.append(_rec(keys.INS.key(), m, T0_NS + i * GRID_NS))
    return out
