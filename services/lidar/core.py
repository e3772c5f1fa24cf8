"""The lidar service's pure core: Ouster packets (+ states) in, cones / obstacle points / odometry / IMU out.

Inputs: RAW_OUSTER_META (SensorMetadata; or the metadata JSON given at construction: the node reads the
settings' file, `service.load_metadata`; the core does no I/O), RAW_OUSTER_LIDAR and
RAW_OUSTER_IMU (RawPacket, header.stamp = receive time on the global base), STATE or TRUTH_STATE (for motion
correction, per `settings.motion`). A scan is complete when its window's last column arrives (or when a
newer frame starts, if that packet was lost). Its stamp is the time of its newest column on the global base
(`timing.ClockMap`); cones are in body at that stamp. With motion correction, a complete scan waits
(`services.runtime.align`, bounded by `settings.align`) until a state at or after that stamp has arrived, then
is processed: a late state is waited for, not extrapolated, so the cones are the same live and offline. A cone's
colour is its track's over scans (`services.lidar.tracks`, in odom with the scan's pose; without a state the
scan's own). Bad input is rejected and counted, never raised.
Packets before the metadata (a replay or a live start: the sensor's UDP packets overtake the metadata message)
are held, up to `settings.metadata_wait_packets` (details `metadata_wait.held`), and handled in arrival order
once it arrives (counted `metadata_wait.released`); only a packet pushed out of a full hold is an error.
Rejections: no_metadata (pushed out of the hold, or still held at the end of input), bad_metadata, bad_packet
(size, type), bad_imu_packet, bad_state, and the aligner's wait_expired, queue_full, out_of_order, end_of_input;
invalid or missing columns and CRC errors are counted by the scan assembler (details()).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from schemas import Header, Message, keys
from schemas import messages as m
from services.common.posebuffer import PoseBuffer
from services.lidar.colour import decide
from services.lidar.motion import ColumnMotion, column_motion
from services.lidar.odometry import KissOdometry
from services.lidar.ouster_meta import MetadataError, SensorInfo
from services.lidar.ouster_packets import PacketError, PacketFormat, decode_imu_packet, decode_lidar_packet
from services.lidar.ouster_scan import LidarScan, ScanAssembler
from services.lidar.pipeline import ConePipeline, ScanCones
from services.lidar.settings import LidarSettings
from services.lidar.timing import ClockMap
from services.lidar.tracks import ConeTracks
from services.runtime.align import Batch, StampAligner
from services.runtime.core import Output, ServiceCore

CONES_KEY = keys.CONES.key()
OBSTACLES_KEY = keys.LIDAR_OBSTACLES.key()
ODOMETRY_KEY = keys.LIDAR_ODOMETRY.key()
IMU_KEY = keys.LIDAR_IMU.key()


class _Pending(NamedTuple):
    """A complete scan waiting for its state: the scan, its column times (global ns, 0 = missing), its stamp."""

    scan: LidarScan
    times: np.ndarray
    t_ref: int


class LidarCore(ServiceCore):
    name = "lidar"

    def __init__(self, settings: LidarSettings, metadata_json: str | None = None) -> None:
        super().__init__()
        self.settings = settings
        self.clock = ClockMap(settings.clock)
        # a state buffer of 1 s; columns before its oldest state (at start-up) follow that state's twist back
        self.poses = PoseBuffer(horizon_s=1.0, max_extrapolation_s=0.3)
        self.align: StampAligner[_Pending] | None = None if settings.motion == "none" else StampAligner(
            settings.align)
        self.info: SensorInfo | None = None
        self._meta_text: str | None = None
        self.scans = 0
        self.last_cones = 0
        self._odo_prev: int | None = None
        self._odo = KissOdometry(settings.odometry) if settings.odometry.enabled else None
        self._held: deque[tuple[str, Message]] = deque()  # packets before the metadata, in arrival order
        if metadata_json is not None:
            self._set_metadata(metadata_json)
            if self.info is None:
                raise MetadataError("<file>", self.last_error)
        self.on(keys.RAW_OUSTER_META, self._on_meta)
        self.on(keys.RAW_OUSTER_LIDAR, self._on_lidar)
        self.on(keys.RAW_OUSTER_IMU, self._on_imu)
        if settings.motion == "state":
            self.on(keys.STATE, self._on_state)
        elif settings.motion == "truth":
            self.on(keys.TRUTH_STATE, self._on_state)

    # --- metadata --------------------------------------------------------------------------------------------
    def _set_metadata(self, text: str) -> None:
        if text == self._meta_text:
            return
        try:
            info = SensorInfo.from_json(text)
            fmt = PacketFormat(info)
        except (MetadataError, PacketError) as e:
            self.reject("bad_metadata", str(e))
            return
        s = self.settings
        self._meta_text, self.info, self.format = text, info, fmt
        self.assembler = ScanAssembler(info)
        self.pipeline = ConePipeline(info, s.mount_xyz, s.mount_rotation, s.ground_z, s.pipeline)
        self.tracks = ConeTracks(s.tracks, len(s.pipeline.colour.classes), s.pipeline.colour.effective_points)
        # the frame's last column in time order: the window's end, or the frame's when the window wraps past 0
        # (896..127: a frame holds 0..127, then 896..1023)
        c0, c1 = info.column_window
        self._last_col = c1 if c0 <= c1 else info.columns_per_frame - 1
        self._expected_cols = int(info.window_mask().sum())
        imu_rot = s.mount_rotation @ info.imu_to_sensor_transform[:3, :3]
        self._imu_rot = imu_rot  # IMU axes in body

    def _on_meta(self, key: str, msg: Message) -> Sequence[Output]:
        self._set_metadata(msg.json)
        if self.info is None or not self._held:
            return ()
        held, self._held = self._held, deque()
        self.counts["metadata_wait.released"] += len(held)
        return [o for k, packet in held for o in self.handle(k, packet)]

    def _hold(self, key: str, msg: Message) -> None:
        """A packet before the metadata: held for it (module doc); a full hold rejects its oldest packet."""
        self._held.append((key, msg))
        if len(self._held) > self.settings.metadata_wait_packets:
            old_key, _ = self._held.popleft()
            kind = "IMU" if old_key == keys.RAW_OUSTER_IMU.key() else "lidar"
            self.reject("no_metadata", f"{kind} packet held longer than {self.settings.metadata_wait_packets} "
                                       "packets for the sensor metadata")

    # --- states ----------------------------------------------------------------------------------------------
    def _on_state(self, key: str, msg: Message) -> Sequence[Output]:
        if isinstance(msg, m.VehicleState):
            x, y, th, vx, vy, r = (float(v) for v in msg.x)
        else:
            x, y, th = (float(v) for v in msg.pose)
            vx, vy, r = float(msg.vel[0]), float(msg.vel[1]), float(msg.yaw_rate)
        try:
            self.poses.add(msg.header.stamp, (x, y, th), (vx, vy, r))
        except ValueError as e:
            self.reject("bad_state", str(e))
            return ()
        assert self.align is not None
        return self._released(self.align.advance(msg.header.stamp))

    # --- IMU -------------------------------------------------------------------------------------------------
    def _on_imu(self, key: str, msg: Message) -> Sequence[Output]:
        if self.info is None:
            self._hold(key, msg)
            return ()
        try:
            imu = decode_imu_packet(msg.data)
        except PacketError as e:
            self.reject("bad_imu_packet", str(e))
            return ()
        self.clock.observe(msg.header.stamp, imu.sys_timestamp_ns)
        stamp = int(self.clock.to_global(imu.gyro_timestamp_ns))
        if stamp <= 0:
            self.reject("bad_imu_packet", "IMU timestamp before the clock's zero")
            return ()
        out = m.Imu(header=Header(stamp, frame="body"), accel=self._imu_rot @ imu.accel,
                    gyro=self._imu_rot @ imu.gyro, mag=np.full(3, np.nan), temperature=float("nan"))
        return [(IMU_KEY, out)]

    # --- lidar -----------------------------------------------------------------------------------------------
    def _on_lidar(self, key: str, msg: Message) -> Sequence[Output]:
        if self.info is None:
            self._hold(key, msg)
            return ()
        try:
            block = decode_lidar_packet(msg.data, self.format)
        except PacketError as e:
            self.reject("bad_packet", str(e))
            return ()
        valid = block.valid.any()
        if valid:
            self.clock.observe(msg.header.stamp, int(block.timestamp[block.valid].max()))
        scans = self.assembler.add(block)
        if valid and self._last_col in block.measurement_id[block.valid]:
            last = self.assembler.flush()
            if last is not None:
                scans.append(last)
        out: list[Output] = []
        for scan in scans:
            out.extend(self._complete(scan))
        return out

    def close(self) -> Sequence[Output]:
        if self.info is None:
            for _ in range(len(self._held)):
                self.reject("no_metadata", "packet without sensor metadata at the end of input")
            self._held.clear()
            return ()
        scan = self.assembler.flush()
        out = self._complete(scan) if scan is not None else []
        if self.align is not None:
            out.extend(self._released(self.align.flush()))
        return out

    def _complete(self, scan: LidarScan) -> list[Output]:
        """A complete scan: its column times on the global base now (the clock map moves on), then processed
        at once without motion correction, or queued until the state covers its newest column."""
        if int(scan.valid.sum()) < self.settings.min_columns * self._expected_cols:
            self.counts["dropped_incomplete_scans"] += 1
            return []
        times = np.where(scan.valid, self.clock.to_global(scan.timestamp), 0)
        pending = _Pending(scan, times, int(times.max()))
        if self.align is None:
            return self._process(pending)
        return self._released(self.align.offer(pending.t_ref, pending))

    def _released(self, batch: Batch[_Pending]) -> list[Output]:
        return batch.apply(self._process, self.reject, "scan without a state at its newest column")

    def _motion(self, times: np.ndarray, t_ref: int) -> ColumnMotion | None:
        if self.settings.motion == "none":
            return None
        valid = times > 0
        # odom: the motion over the sweep, without the jumps of the filter's position corrections (posebuffer)
        poses = self.poses.poses(np.append(times[valid], t_ref), frame="odom")
        if poses is None:
            self.counts["motion_uncorrected"] += 1
            return None
        full = np.repeat(poses[-1:], len(times), axis=0)
        full[valid] = poses[:-1]
        return column_motion(full, poses[-1])

    def _process(self, pending: _Pending) -> list[Output]:
        """One scan -> its outputs (CONES, LIDAR_OBSTACLES, LIDAR_ODOMETRY)."""
        s = self.settings
        scan, times, t_ref = pending
        res = self.pipeline.process(scan.range, scan.reflectivity, self._motion(times, t_ref))
        self.scans += 1
        self.last_cones = len(res.xy)
        colour, confidence = self._track_colour(res, t_ref)
        out: list[Output] = [(CONES_KEY, m.Cones(header=Header(t_ref, frame="body"), xy=res.xy, cov=res.cov,
                                                 colour=colour, colour_confidence=confidence, points=res.points))]
        if s.obstacles_every > 0:
            out.append((OBSTACLES_KEY, self._obstacles_msg(res, times, t_ref)))
        if self._odo is not None:
            step = self._odo.step(res.obstacles)
            if step is not None and self._odo_prev is not None:
                out.append((ODOMETRY_KEY, m.LidarOdometry(header=Header(t_ref, frame="body"),
                                                          stamp_from=self._odo_prev, delta=step.delta,
                                                          cov=step.cov)))
            self._odo_prev = t_ref
        return out

    def _track_colour(self, res: ScanCones, t_ref: int) -> tuple[np.ndarray, np.ndarray]:
        """The cones' colour and confidence from their tracks (services.lidar.tracks), or this scan's alone
        without tracking or without the scan's odom pose."""
        if not self.settings.tracks.enabled or self.settings.motion == "none" or len(res.xy) == 0:
            return res.colour, res.confidence
        pose = self.poses.poses(np.array([t_ref]), frame="odom")
        if pose is None:
            self.counts["tracks_skipped"] += 1
            return res.colour, res.confidence
        x, y, th = pose[0]
        c, s = np.cos(th), np.sin(th)
        odom = np.column_stack([x + c * res.xy[:, 0] - s * res.xy[:, 1], y + s * res.xy[:, 0] + c * res.xy[:, 1]])
        scores, n, _ = self.tracks.update(odom, res.scores, res.points.astype(np.float64))
        codes, conf, _ = decide(self.settings.pipeline.colour, scores, n)
        return codes, conf

    def _obstacles_msg(self, res: ScanCones, times: np.ndarray, stamp: int) -> m.PointCloud:
        k = slice(None, None, self.settings.obstacles_every)
        return m.PointCloud(header=Header(stamp, frame="body"), xyz=res.obstacles[k].astype(np.float32),
                            intensity=res.obstacle_refl[k].astype(np.float32),
                            ring=res.obstacle_ring[k].astype(np.uint16),
                            time_offset_ns=(times[res.obstacle_col[k]] - stamp).astype(np.int64))

    def details(self) -> dict[str, float]:
        d: dict[str, float] = {"scans": float(self.scans), "cones_last_scan": float(self.last_cones)}
        if self.align is not None:
            d |= {"align.waiting": float(len(self.align)), "align.waited": float(self.align.waited)}
        if self.info is not None:
            d.update({f"scan.{k}": float(v) for k, v in self.assembler.counters.items()})
            d["tracks"] = float(len(self.tracks))
        if self._held:
            d["metadata_wait.held"] = float(len(self._held))
        if self.clock.ready:
            d["clock_offset_s"] = self.clock.offset_ns / 1e9
        return d
