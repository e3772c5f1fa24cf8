"""The live simulator: the engine's emissions paced in real time onto the car's real transports.

- CAN frames -> python-can `fsdloop` buses through the loopback hub this process runs ([interfaces.canhub]).
  [sim] can_stamps = "receive": receivers stamp them with their own clock on receipt, as socketcan does on
  the car; "simulated": each frame carries the simulated DCU's receive time (the engine's clock model, as in
  `fsd sim` recordings), so a simulator that falls behind real time on a loaded machine does not look like a
  DCU clock running 10 % slow to the gateway's PPS sync (which rejects that as implausible drift and then
  publishes nothing). `fsd run` uses "simulated".
- VN-300 packets -> a pseudo-terminal whose slave is linked at [interfaces.vn300].port (or UDP), which the ins
  service opens as a serial port.
- Ouster packets -> UDP on 127.0.0.1 ([interfaces.ouster] ports).
- Truth -> Zenoh (fsd/truth/...), through the node shell.

The run's global time is GPS time now: `epoch = GPS(now)`, so device times are the real clock's.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from schemas import Message
from services.common.timebase import NS_PER_S, unix_to_gps_ns
from services.sim.engine import SimEngine

log = logging.getLogger("fsd.sim")
CAN_STAMPS = ("receive", "simulated")


class LiveTransports:
    """Opens the device transports of the car config and writes emissions to them."""

    def __init__(self, config, can_stamps: str = "receive") -> None:
        import can

        from services.canbus.hub import CanHub
        from services.sim.wire_vn300 import PtyWriter, UdpWriter

        if can_stamps not in CAN_STAMPS:
            raise ValueError(f"sim.can_stamps must be one of {CAN_STAMPS}, got {can_stamps!r}")
        self.simulated_can_stamps = can_stamps == "simulated"
        hub_cfg = config.section("interfaces.canhub")
        self.hub = CanHub(port=int(hub_cfg.get("port", 0)), host=str(hub_cfg.get("host", "127.0.0.1"))).start()
        self.buses = {
            bus: can.Bus(channel=str(cfg["channel"]), interface="fsdloop", port=self.hub.port,
                         preserve_timestamps=self.simulated_can_stamps)
            for bus, cfg in config.section("interfaces.can").items()
        }
        vn = config.section("interfaces.vn300")
        if vn.get("kind", "serial") == "udp":
            self.vn300 = UdpWriter(int(vn.get("udp_port", 7510)))
        else:
            self.vn300 = PtyWriter(str(vn.get("port")))
        self.lidar = None
        ou = config.section("interfaces.ouster")
        try:
            from services.sim.lidar_sim import UdpPacketSender
        except ImportError:
            pass
        else:
            self.lidar = UdpPacketSender(host=str(ou.get("host", "127.0.0.1")),
                                         lidar_port=int(ou.get("lidar_port", 7502)),
                                         imu_port=int(ou.get("imu_port", 7503)))
        self.counts = {"can": 0, "vn300": 0, "ouster": 0, "can_errors": 0}

    def write(self, channel: str, payload: object, rx_time_s: float = 0.0) -> None:
        """rx_time_s: the receive time a CAN frame carries (with simulated stamps)."""
        import can

        if channel.startswith("can:"):
            aid, data = payload  # type: ignore[misc]
            try:
                self.buses[channel[4:]].send(can.Message(timestamp=rx_time_s, arbitration_id=aid, data=data,
                                                         is_extended_id=aid > 0x7FF))
                self.counts["can"] += 1
            except can.CanError:
                self.counts["can_errors"] += 1
        elif channel == "vn300":
            self.vn300.write(payload)  # type: ignore[arg-type]
            self.counts["vn300"] += 1
        elif channel in ("ouster_lidar", "ouster_imu") and self.lidar is not None:
            if channel == "ouster_lidar":
                self.lidar.send_lidar([payload])
            else:
                self.lidar.send_imu(payload)
            self.counts["ouster"] += 1

    def close(self) -> None:
        for b in self.buses.values():
            b.shutdown()
        self.vn300.close()
        if self.lidar is not None:
            self.lidar.close()
        self.hub.stop()


class LiveSim:
    """A node-shell Source: runs the engine in real time until the car is done, then sets `stop`."""

    def __init__(self, make_engine: Callable[[int], SimEngine], config, speed: float = 1.0,
                 can_stamps: str = "receive") -> None:
        self.make_engine, self.config, self.speed, self.can_stamps = make_engine, config, speed, can_stamps
        self.engine: SimEngine | None = None
        self.transports: LiveTransports | None = None

    def __call__(self, emit: Callable[[str, Message], None], stop: threading.Event) -> None:
        self.transports = transports = LiveTransports(self.config, self.can_stamps)
        simulated = transports.simulated_can_stamps
        # The run starts at the next whole second after the engine is built, so that the simulated devices' GPS
        # time is the host's GPS time (building the engine takes a fraction of a second).
        epoch = (unix_to_gps_ns(time.time_ns()) // NS_PER_S + 2) * NS_PER_S
        self.engine = engine = self.make_engine(epoch)
        wait_ns = epoch - unix_to_gps_ns(time.time_ns())
        if wait_ns > 0:
            time.sleep(wait_ns / 1e9)
        wall0 = time.monotonic_ns() - (unix_to_gps_ns(time.time_ns()) - epoch)
        self.lag_ns = 0
        try:
            for e in engine.emissions():
                if stop.is_set():
                    break
                due = wall0 + (e.t_ns - epoch) / self.speed
                delay = (due - time.monotonic_ns()) / 1e9
                self.lag_ns = max(0, int(-delay * 1e9))  # > 0: behind real time, the machine is overloaded
                if delay > 0.0005:
                    time.sleep(delay)
                if isinstance(e.payload, Message):
                    emit(e.channel, e.payload)
                elif simulated and e.channel.startswith("can:"):
                    transports.write(e.channel, e.payload, engine.dcu_receive_ns(e.t_ns) / NS_PER_S)
                else:
                    transports.write(e.channel, e.payload)
            log.info("simulation finished: %s", self.transports.counts)
        finally:
            self.transports.close()
            stop.set()  # the run is over: the service exits 0, and `fsd run` ends

    def progress(self) -> dict[str, float]:
        e = self.engine
        if e is None:
            return {}
        sc = e.scenario
        return {"sim_s": sc.t_ns / 1e9, "lap": float(sc.line.laps_done(sc.driver.s)), "done": float(sc.done),
                "lag_ms": getattr(self, "lag_ns", 0) / 1e6,
                **{f"sent.{k}": float(v) for k, v in (self.transports.counts if self.transports else {}).items()}}

