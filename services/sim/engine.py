"""The simulator engine: scenario + sensor models + device wire formats + clocks -> timed emissions.

One engine serves both modes:
- fast (`fsd sim -o run.mcap`): emissions become MCAP records of the raw keys the drivers would have recorded
  (fsd/raw/can/<bus>, fsd/raw/vn300, fsd/raw/ouster/...), plus the truth; as fast as the CPU allows.
- live (`fsd run`, `fsd service sim`): emissions are written, paced in real time, to the real transports (CAN
  loopback hub, VN-300 pseudo-terminal, Ouster UDP) and the truth to Zenoh.

Time: simulation time t (ns from 0) maps to the global base as `epoch_ns + t`. The DCU's receive clock (CAN and
serial receive times) runs with its own offset and drift ([sim.clocks] in the car config); the gateway and ins
services must recover the global base from GNSS time / PPS and the VN-300's GPS time.
"""

from __future__ import annotations

import bisect
import heapq
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from schemas import Header, Message, encode, keys
from schemas import messages as m
from services.common.angles import wrap
from services.common.geodesy import EnuFrame, lla_to_ecef
from services.common.record import Record
from services.common.timebase import NS_PER_S, SIM_EPOCH_NS
from services.runtime.carconfig import CarConfig
from services.sim.faults import FaultPlan
from services.sim.scenario import Commander, Scenario, TruthSample
from services.sim.sensors import Measurement, SensorSuite
from services.sim.track import Track
from services.sim.wire_vn300 import GnssAntennaFix

TRUTH_RATE_HZ = 200.0
# Default geodetic origin of the simulated world: the FSG track at Hockenheim.
DEFAULT_ORIGIN_DEG = (49.3297, 8.5735, 103.0)
CAN_LATENCY_NS = 200_000  # frame transmission + controller, measurement -> receive
SERIAL_BAUD = 921_600
LIDAR_IMU_PERIOD_NS = 10_000_000  # the Ouster IMU at 100 Hz (thesis table 3.2)


@dataclass(slots=True)
class Emission:
    """Something leaves a device (or the truth source) at global time t_ns.

    channel: "can:<bus>", "vn300", "ouster_lidar", "ouster_imu", or a Zenoh key for messages (truth).
    """

    t_ns: int
    channel: str
    payload: bytes | tuple[int, bytes] | Message


class DeviceClock:
    """A device's clock: reads epoch-based global time with an offset, a drift and optional steps."""

    def __init__(self, offset_s: float, drift_ppm: float) -> None:
        self.offset_ns = int(offset_s * NS_PER_S)
        self.drift = drift_ppm * 1e-6

    def read(self, global_ns: int, elapsed_ns: int, step_ns: int = 0) -> int:
        return global_ns + self.offset_ns + int(elapsed_ns * self.drift) + step_ns


class SimEngine:
    def __init__(self, config: CarConfig, track: Track, laps: int | None = None, seed: int = 0,
                 lidar: bool = True, faults: FaultPlan | None = None, epoch_ns: int = SIM_EPOCH_NS,
                 t_max_s: float = 900.0, commander: Commander | None = None) -> None:
        """`commander`: the car's own driver (services/sim/closed_loop.py), else the truth driver."""
        self.cfg, self.track, self.seed = config, track, seed
        self.epoch_ns = epoch_ns
        self.scenario = Scenario(track, laps, commander=commander)
        self.sensors = SensorSuite(config, seed)
        self.faults = faults or FaultPlan([], seed)
        lat, lon, alt = config.get("sim.origin_lla_deg", list, list(DEFAULT_ORIGIN_DEG))
        self.origin = EnuFrame(math.radians(lat), math.radians(lon), alt)
        self.dcu = DeviceClock(config.get("sim.clocks.dcu_offset_s", float, 0.0),
                               config.get("sim.clocks.dcu_drift_ppm", float, 0.0))
        self.t_max_ns = int(t_max_s * NS_PER_S)
        # once the car is done, the run goes on while this says so (t_ns): the live car waits for its AS to
        # report the mission finished (services/sim/live.py BusCommander.runs_on); None: it ends at done
        self.runs_on: Callable[[int], bool] | None = None
        self.truth_period_ns = round(NS_PER_S / TRUTH_RATE_HZ)
        self._next_truth = 0
        self._next_pps = 0
        self._truth_seq = 0
        self.lidar_enabled = lidar
        self._pose_t: list[int] = []  # recent truth poses, for the LiDAR's per-column poses
        self._pose_v: list[tuple[float, float, float]] = []
        self._init_wires()

    # --- wires (device formats) -----------------------------------------------------------------------------
    def _init_wires(self) -> None:
        from services.sim.wire_can import CanWire
        from services.sim.wire_vn300 import Vn300Wire

        self.can = CanWire(self.cfg, seed=self.seed)
        self.vn300 = Vn300Wire()
        self.lidar = None
        if self.lidar_enabled:
            from services.sim.lidar_sim import LidarSim, LidarSimConfig

            ref = round(self.cfg.get("sim.clocks.ouster_ref_gps_s", float, self.epoch_ns / NS_PER_S) * NS_PER_S)
            cfg = LidarSimConfig.from_car_config(self.cfg, clock_ref_ns=ref)
            self.lidar = LidarSim(cfg, self.track.cones_xy, self.track.colours, self.seed)

    def _lla(self, enu: np.ndarray) -> tuple[float, float, float]:
        lla = self.origin.to_lla(float(enu[0]), float(enu[1]), float(enu[2]))
        return float(lla[0]), float(lla[1]), float(lla[2])

    # --- emissions ------------------------------------------------------------------------------------------
    def static_messages(self) -> list[tuple[str, Message]]:
        """Latched facts of the run: the world origin and the true cone map."""
        ecef = lla_to_ecef(self.origin.lat0, self.origin.lon0, self.origin.alt0)
        origin = m.EnuReference(header=Header(self.epoch_ns), lat=self.origin.lat0, lon=self.origin.lon0,
                                alt=self.origin.alt0, ecef=np.asarray(ecef, float))
        n = len(self.track.cones_xy)
        cones = m.ConeMap(header=Header(self.epoch_ns), ids=np.arange(n, dtype=np.uint32), xy=self.track.cones_xy,
                          cov=np.zeros((n, 2, 2)), colour=self.track.colours.astype(np.uint8),
                          sightings=np.zeros(n, np.uint32))
        return [(keys.TRUTH_ORIGIN.key(), origin), (keys.TRUTH_CONES.key(), cones)]

    def _truth(self, s: TruthSample) -> m.TruthState:
        return m.TruthState(
            header=Header(self.epoch_ns + s.t_ns), pose=np.array([s.x, s.y, s.yaw]), vel=np.array([s.vx, s.vy]),
            yaw_rate=s.yaw_rate, accel=np.array([s.ax, s.ay]), wheel_omega=np.asarray(s.wheel_omega, float),
            steering=s.steer, brakes=np.array([s.brake_pressure_front, s.brake_pressure_rear]),
            slip_angle=s.slip_angle, lap=int(s.lap))

    def _apply_faults(self, meas: list[Measurement]) -> list[Measurement]:
        out = []
        period_s = 1.0 / self.sensors.rates["gnss"]
        for x in meas:
            t_s = x.t_ns / NS_PER_S
            sensor = "gnss" if x.kind in ("gnss1", "gnss2") else x.kind
            if self.faults.dropped(x.kind, t_s) or (sensor != x.kind and self.faults.dropped(sensor, t_s)):
                continue
            if x.kind in ("gnss1", "gnss2"):
                off = self.faults.gnss_offset(x.kind, t_s, period_s)
                if off is not None:
                    x.values["enu"] = x.values["enu"] + off
            out.append(x)
        return out

    def _device_emissions(self, x: Measurement) -> list[Emission]:
        t_global = self.epoch_ns + x.t_ns
        if self.can.measurement(x.kind, t_global, x.values):
            return []  # queued on the bus; leaves through _can_due
        packet = self._vn300_packet(x, t_global)
        if packet is None:
            return []
        # serial transmission: the packet is complete once its last byte is on the wire (10 bits per byte)
        t_rx = t_global + int(len(packet) * 10 * NS_PER_S / SERIAL_BAUD)
        return [Emission(self.sensors.errors.vn300_link.delay("vn300", t_rx), "vn300", packet)]

    def _vn300_packet(self, x: Measurement, t_global: int) -> bytes | None:
        v = x.values
        if x.kind == "imu":
            return self.vn300.imu(t_global, v["accel"], v["gyro"], v["mag"], v["temperature"], v["pressure"])
        if x.kind == "ins":
            lat, lon, alt = self._lla(v["enu"])
            return self.vn300.ins(t_global, lat, lon, alt, v["heading"], 0.0, 0.0, v["vel_ned"], v["pos_u"],
                                  v["vel_u"])
        if x.kind in ("gnss1", "gnss2"):
            self._gnss_pending[x.kind] = v
            return None
        if x.kind == "heading":
            fixes = [self._antenna_fix(t_global, self._gnss_pending.pop(n, None)) for n in ("gnss1", "gnss2")]
            if all(f.fix == 0 for f in fixes):
                return None
            return self.vn300.gnss(t_global, fixes[0], fixes[1], v["heading"], v["std"])
        return None

    def _antenna_fix(self, t_global: int, g: dict | None) -> GnssAntennaFix:
        """One receiver's part of output 3; a receiver without a fix (outage) reports fix type 0."""
        if g is None:
            return GnssAntennaFix(t_global, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), (99.0, 99.0, 99.0), fix=0, num_sats=0)
        lat, lon, alt = self._lla(g["enu"])
        return GnssAntennaFix(t_global, lat, lon, alt, tuple(g["vel_ned"]), tuple(g["pos_std"]), fix=int(g["fix"]),
                              num_sats=int(g["num_sats"]))

    def _pps(self, t_ns: int) -> None:
        """PPS edges (and the GNSS time frames labelling them) on the vehicle bus, each whole GPS second."""
        while self._next_pps <= t_ns:
            edge = self._edge_global(self._next_pps)
            self.can.pps(edge, edge)
            self._next_pps = edge - self.epoch_ns + NS_PER_S

    def _can_due(self, t_ns: int) -> list[Emission]:
        return [self._can_emission(f) for f in self.can.due(self.epoch_ns + t_ns)]

    def _can_emission(self, f) -> Emission:
        """A frame leaves the bus for the DCU's controller CAN_LATENCY_NS (plus the link's jitter) after it is on
        the bus."""
        t = self.sensors.errors.can_link.delay(f"can:{f.bus}", f.t_ns + CAN_LATENCY_NS)
        return Emission(t, f"can:{f.bus}", (f.arbitration_id, f.data))

    def _edge_global(self, t_ns: int) -> int:
        """The next whole GPS second at or after epoch + t_ns."""
        g = self.epoch_ns + t_ns
        return -(-g // NS_PER_S) * NS_PER_S

    def dcu_receive_ns(self, t_ns: int) -> int:
        """The DCU's own clock when it receives something at global time t_ns (offset, drift, clock-jump faults)."""
        elapsed = t_ns - self.epoch_ns
        return self.dcu.read(t_ns, elapsed, self.faults.clock_step_ns(elapsed / NS_PER_S))

    def emissions(self) -> Iterator[Emission]:
        """Every emission of the run in time order, until the car is done (or t_max)."""
        self._gnss_pending: dict[str, dict] = {}
        for key, msg in self.static_messages():
            yield Emission(self.epoch_ns, key, msg)
        if self.lidar is not None:
            yield Emission(self.epoch_ns, keys.RAW_OUSTER_META.key(),
                           m.SensorMetadata(header=Header(self.epoch_ns), source="ouster:sim",
                                            json=self.lidar.metadata_json()))
        heap: list[tuple[int, int, Emission]] = []
        order = 0
        truth = self.scenario.sample()
        next_sweep = 0
        next_lidar_imu = 0
        while True:
            batch: list[Emission] = []
            if truth.t_ns >= self._next_truth:
                self._next_truth += self.truth_period_ns
                batch.append(Emission(self.epoch_ns + truth.t_ns, keys.TRUTH_STATE.key(), self._truth(truth)))
            for x in self._apply_faults(self.sensors.step(truth)):
                batch.extend(self._device_emissions(x))
            self._pps(truth.t_ns)
            batch.extend(self._can_due(truth.t_ns))
            if self.lidar is not None:
                self.lidar_track(truth)
                if truth.t_ns >= next_lidar_imu:
                    batch.append(Emission(self.epoch_ns + truth.t_ns, "ouster_imu",
                                          self.lidar.imu_packet(self.epoch_ns + truth.t_ns, truth)))
                    next_lidar_imu += LIDAR_IMU_PERIOD_NS
                while truth.t_ns >= next_sweep + self.lidar.period_ns and not self.faults.dropped(
                        "lidar", next_sweep / NS_PER_S):
                    batch.extend(self._lidar_sweep(next_sweep, truth.t_ns))
                    next_sweep += self.lidar.period_ns
            for e in batch:
                heapq.heappush(heap, (e.t_ns, order, e))
                order += 1
            # everything due before the current time can go: later steps only add later emissions
            horizon = self.epoch_ns + truth.t_ns
            while heap and heap[0][0] <= horizon:
                yield heapq.heappop(heap)[2]
            if (truth.done and not (self.runs_on is not None and self.runs_on(truth.t_ns))) \
                    or truth.t_ns >= self.t_max_ns or self.scenario.off_course:
                break
            truth = self.scenario.step()
        for e in map(self._can_emission, self.can.drain()):
            heapq.heappush(heap, (e.t_ns, order, e))
            order += 1
        while heap:
            yield heapq.heappop(heap)[2]

    # --- LiDAR (optional until its simulator lands) ---------------------------------------------------------
    def lidar_track(self, truth: TruthSample) -> None:
        """Keep the last ~0.4 s of poses: a sweep (<= 0.1 s) is cast from them once it is complete."""
        self._pose_t.append(truth.t_ns)
        self._pose_v.append((truth.x, truth.y, truth.yaw))
        if len(self._pose_t) > 400:
            del self._pose_t[:200], self._pose_v[:200]

    def _pose_at(self, t_global_ns: int) -> tuple[float, float, float]:
        t = t_global_ns - self.epoch_ns
        ts, vs = self._pose_t, self._pose_v
        i = bisect.bisect_left(ts, t)
        if i <= 0:
            return vs[0]
        if i >= len(ts):
            return vs[-1]
        (x0, y0, a0), (x1, y1, a1) = vs[i - 1], vs[i]
        w = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
        da = wrap(a1 - a0)
        return x0 + w * (x1 - x0), y0 + w * (y1 - y0), a0 + w * da

    def _poses_at(self, t_global_ns: np.ndarray) -> np.ndarray:
        """`_pose_at` for many times at once (the same floating-point operations, so the same poses)."""
        t = np.asarray(t_global_ns, dtype=np.int64) - self.epoch_ns
        ts = np.asarray(self._pose_t, dtype=np.int64)
        vs = np.asarray(self._pose_v, dtype=float)
        i = np.searchsorted(ts, t, side="left")
        lo, hi = np.clip(i - 1, 0, len(ts) - 1), np.clip(i, 0, len(ts) - 1)
        (x0, y0, a0), (x1, y1, a1) = vs[lo].T, vs[hi].T
        span = ts[hi] - ts[lo]
        w = np.divide(t - ts[lo], span, out=np.zeros(len(t)), where=span > 0)
        da = np.remainder(a1 - a0 + math.pi, 2 * math.pi) - math.pi
        out = np.stack([x0 + w * (x1 - x0), y0 + w * (y1 - y0), a0 + w * da], axis=1)
        out[i <= 0] = vs[0]
        out[i >= len(ts)] = vs[-1]
        return out

    def _lidar_sweep(self, t0_ns: int, now_ns: int) -> list[Emission]:
        """A whole sweep, cast once its last column's pose is known, so its packets leave at the sweep's end
        (the real sensor streams them during the sweep; the lidar service stamps by the packets' own
        timestamps, so only latency differs)."""
        packets = self.lidar.sweep(self.epoch_ns + t0_ns, self._pose_at, self._poses_at)
        return [Emission(self.epoch_ns + now_ns + i * 1000, "ouster_lidar", p) for i, p in enumerate(packets)]


def to_records(engine: SimEngine) -> Iterator[Record]:
    """Fast mode: emissions -> MCAP records of raw keys (what the drivers would record) plus truth.

    log_time = delivery time on the global base (delays/duplicates from the fault plan applied), stamp = the
    driver's receive time on the global base, rx_time_ns = the DCU's own clock at receive.
    """
    seq: dict[str, int] = {}
    pending: list[tuple[int, int, Record]] = []
    order = 0
    for e in engine.emissions():
        rx = engine.dcu_receive_ns(e.t_ns)
        if isinstance(e.payload, Message):
            key, msg = e.channel, e.payload
        elif e.channel.startswith("can:"):
            bus = e.channel[4:]
            aid, data = e.payload
            key = keys.RAW_CAN.key(bus=bus)
            msg = m.CanFrame(header=Header(e.t_ns), bus=bus, arbitration_id=aid, is_extended=aid > 0x7FF,
                             dlc=len(data), data=data, rx_time_ns=max(0, rx))
        else:
            key = {"vn300": keys.RAW_VN300, "ouster_lidar": keys.RAW_OUSTER_LIDAR,
                   "ouster_imu": keys.RAW_OUSTER_IMU}[e.channel].key()
            msg = m.RawPacket(header=Header(e.t_ns), source=f"sim:{e.channel}", data=e.payload, rx_time_ns=max(0, rx))
        n = seq.get(key, 0)
        seq[key] = n + 1
        msg.header.seq = n
        payload = encode(msg, key)
        for delay in engine.faults.delivery(key):
            rec = Record(key, payload, msg.header.stamp, e.t_ns + int(delay * NS_PER_S), n)
            heapq.heappush(pending, (rec.log_time, order, rec))
            order += 1
        while pending and pending[0][0] <= e.t_ns:
            yield heapq.heappop(pending)[2]
    while pending:
        yield heapq.heappop(pending)[2]
