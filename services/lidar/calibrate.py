"""Sensor referencing (thesis 3.4): the LiDAR's mounting yaw and x/y offset from a scan of cones at known
positions. `fsd calibrate lidar --layout FILE CAPTURE`.

The car is parked; FILE is an FS cone CSV (tag,x,y,...) of the cones in its body frame. CAPTURE is an Ouster
pcap (with --meta) or an MCAP recording holding RAW_OUSTER_LIDAR (+ RAW_OUSTER_META). Every scan runs through
the cone pipeline with the configured mounting (no motion correction); the detections of all scans are
associated with the layout (nearest neighbour, gate shrinking from `gate_m` to `final_gate_m`) and a 2-D
rigid transform (Kabsch) maps them onto it: layout = R(dyaw) det + t. The corrected mounting is then
yaw' = yaw + dyaw, xy' = R(dyaw) xy + t. It is printed in body and as the [mounting.lidar] CAD values.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from schemas import Header, decode, keys
from schemas import messages as m
from services.common.errors import InputError, naming
from services.lidar.core import CONES_KEY, LidarCore
from services.lidar.odometry import OdometryParams
from services.lidar.service import load_metadata
from services.lidar.settings import from_config
from services.runtime.carconfig import CAD_TO_BODY, CarConfig, load


class CalibrationError(InputError):
    """Too few cones associated, or an unreadable capture / layout."""


@dataclass(frozen=True)
class MountingCorrection:
    dyaw: float  # rad
    dxy: np.ndarray  # t of layout = R(dyaw) det + t
    yaw: float  # corrected mounting yaw in body
    xy: np.ndarray  # corrected mounting x, y in body
    residual_rms_m: float
    matched: int


def rigid_2d(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray]:
    """Least-squares rotation angle and translation with dst ~ R src + t (Kabsch in 2-D)."""
    cs, cd = src.mean(0), dst.mean(0)
    a, b = src - cs, dst - cd
    h = a.T @ b
    ang = float(np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1]))
    c, s = np.cos(ang), np.sin(ang)
    return ang, cd - np.array([[c, -s], [s, c]]) @ cs


def estimate_correction(detections: Sequence[np.ndarray], layout_xy: np.ndarray, mount_xy: np.ndarray,
                        mount_yaw: float, gate_m: float = 1.0, final_gate_m: float = 0.25,
                        iterations: int = 8, min_matches: int = 4) -> MountingCorrection:
    det = np.concatenate([np.asarray(d, float).reshape(-1, 2) for d in detections]) if detections else np.zeros((0, 2))
    tree = cKDTree(layout_xy)
    ang, t = 0.0, np.zeros(2)
    gates = np.geomspace(gate_m, final_gate_m, iterations)
    for gate in gates:
        c, s = np.cos(ang), np.sin(ang)
        moved = det @ np.array([[c, -s], [s, c]]).T + t
        d, j = tree.query(moved, distance_upper_bound=gate)
        ok = np.isfinite(d)
        if ok.sum() < min_matches:
            raise CalibrationError(f"only {int(ok.sum())} detections within {gate:.2f} m of a layout cone")
        ang, t = rigid_2d(det[ok], layout_xy[j[ok]])
    c, s = np.cos(ang), np.sin(ang)
    rot = np.array([[c, -s], [s, c]])
    res = det[ok] @ rot.T + t - layout_xy[j[ok]]
    return MountingCorrection(dyaw=ang, dxy=t, yaw=float(mount_yaw + ang), xy=rot @ mount_xy + t,
                              residual_rms_m=float(np.sqrt((res ** 2).sum(1).mean())), matched=int(ok.sum()))


def detect_cones(cfg: CarConfig, records: Iterable, metadata_json: str | None = None) -> list[np.ndarray]:
    """Cone positions (body, configured mounting) of every scan in the records."""
    settings = from_config(cfg, motion="none", odometry=OdometryParams(enabled=False), obstacles_every=0)
    core = LidarCore(settings, metadata_json=metadata_json if metadata_json is not None else load_metadata(settings))
    from services.runtime.harness import drive
    return [decode(r.key, r.payload).xy for r in drive(core, records) if r.key == CONES_KEY]


def _pcap_records(path: Path, lidar_port: int) -> list:
    from schemas import encode
    from services.common.record import Record
    from services.lidar.pcap import PcapReader
    out = []
    with open(path, "rb") as f:
        for i, dg in enumerate(PcapReader(f)):
            key = (keys.RAW_OUSTER_LIDAR if dg.dst_port == lidar_port else keys.RAW_OUSTER_IMU).key()
            msg = m.RawPacket(header=Header(dg.timestamp_ns), source=f"pcap:{dg.dst_port}", data=dg.payload,
                              rx_time_ns=dg.timestamp_ns)
            out.append(Record(key, encode(msg, key), dg.timestamp_ns, dg.timestamp_ns, i))
    return out


def corrected_cad(cfg: CarConfig, corr: MountingCorrection) -> dict[str, list[float]]:
    """The [mounting.lidar] values for the corrected mounting (z, roll and pitch kept)."""
    body = cfg.mounting("lidar").xyz.copy()
    body[:2] = corr.xy
    imu_cad = cfg.vector("mounting.imu.cad_xyz", 3)
    cad_xyz = CAD_TO_BODY.T @ body + imu_cad
    rpy = cfg.vector("mounting.lidar.cad_rpy_deg", 3)
    rpy[2] = np.degrees(corr.yaw)  # a yaw about z is the same angle in CAD and body (both z up)
    return {"cad_xyz": [round(float(v), 4) for v in cad_xyz], "cad_rpy_deg": [round(float(v), 3) for v in rpy]}


def cmd_calibrate_lidar(args: argparse.Namespace) -> int:
    from services.common.cone_table import read_cone_table
    cfg = load(args.config)
    layout = read_cone_table(args.layout, "layout").xy
    cap = Path(args.capture)
    meta = None
    if args.meta:
        from services.lidar.ouster_meta import SensorInfo
        raw = Path(args.meta).read_bytes()
        with naming(f"metadata {args.meta}"):  # checked here, so that its errors name the file
            SensorInfo.from_json(raw)
        meta = raw.decode()
    if cap.suffix == ".mcap":
        from services.recorder.mcap_io import read_records
        records = list(read_records(cap))
    else:
        if meta is None:
            raise CalibrationError("a pcap capture needs --meta (the sensor metadata JSON)")
        with naming(f"capture {cap}"):
            records = _pcap_records(cap, cfg.get("interfaces.ouster.lidar_port", int, 7502))
    mount = cfg.mounting("lidar")
    with naming(f"capture {cap}"):  # its metadata, its packets, too few of its cones on the layout
        corr = estimate_correction(detect_cones(cfg, records, meta), layout, mount.xy, mount.yaw)
    out = {"scans_matched_cones": corr.matched, "residual_rms_m": round(corr.residual_rms_m, 4),
           "yaw_correction_deg": round(float(np.degrees(corr.dyaw)), 3),
           "xy_correction_m": [round(float(v), 4) for v in corr.xy - mount.xy],
           "body_xy_m": [round(float(v), 4) for v in corr.xy], "body_yaw_deg": round(float(np.degrees(corr.yaw)), 3),
           "mounting.lidar": corrected_cad(cfg, corr)}
    print(json.dumps(out))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("lidar", help="LiDAR mounting yaw and x/y from a parked scan of known cones")
    p.add_argument("capture", help="Ouster pcap (with --meta) or MCAP recording of the parked car")
    p.add_argument("--layout", required=True, help="FS cone CSV (tag,x,y,...) in the car's body frame")
    p.add_argument("--meta", help="sensor metadata JSON (pcap captures)")
    p.add_argument("--config", help="car config (default deploy/car.toml)")
    p.set_defaults(func=cmd_calibrate_lidar)
