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
- With a stack driver ([sim] driver = "stack", `fsd run --mission M`) the car also listens: `BusCommander`
  reads the DV_* frames the gateway writes to the vehicle bus (the same fsdloop transport) and its actuator
  ECUs (`closed_loop.DvActuators`) give the vehicle model its demand, as in the fast closed loop.

The run's global time is GPS time now: `epoch = GPS(now)`, so device times are the real clock's.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from schemas import Header, Message, keys
from schemas.messages import Clock
from services.common.errors import InputError
from services.common.timebase import NS_PER_S, unix_to_gps_ns
from services.control.as_state import AsState
from services.runtime.clock import ClockFile
from services.sim.engine import SimEngine
from services.sim.vehicle import Command, VehicleParams, VehicleState

log = logging.getLogger("fsd.sim")
CAN_STAMPS = ("receive", "simulated")
DRIVERS = ("truth", "stack")
DV_BUS = "vehicle"  # the [interfaces.can] bus of the DV_* frames (deploy/dbc/vehicle.dbc)
CLOCK_PERIOD_NS = 5_000_000  # fsd/clock every 5 ms of simulated time (the lidar IMU's 10 ms on every second tick)


@contextmanager
def _device(key: str, value: object) -> Iterator[None]:
    """An OSError opening a transport (a port in use, a folder that is not there) becomes an InputError that
    names its config section: one line, exit 2, and `fsd run` stops with it."""
    try:
        yield
    except OSError as e:
        raise InputError(f"{key} = {value!r}: cannot open it: {e.strerror or e}") from e


class LiveTransports:
    """Opens the device transports of the car config and writes emissions to them."""

    def __init__(self, config, can_stamps: str = "receive") -> None:
        import can

        from services.canbus.hub import CanHub
        from services.sim.wire_vn300 import PtyWriter, UdpWriter

        if can_stamps not in CAN_STAMPS:
            raise InputError(f"sim.can_stamps must be one of {CAN_STAMPS}, got {can_stamps!r}")
        self.simulated_can_stamps = can_stamps == "simulated"
        hub_cfg = config.section("interfaces.canhub")
        with _device("interfaces.canhub.port", hub_cfg.get("port", 0)):
            self.hub = CanHub(port=int(hub_cfg.get("port", 0)), host=str(hub_cfg.get("host", "127.0.0.1"))).start()
        self.buses = {
            bus: can.Bus(channel=str(cfg["channel"]), interface="fsdloop", port=self.hub.port,
                         preserve_timestamps=self.simulated_can_stamps)
            for bus, cfg in config.section("interfaces.can").items()
        }
        vn = config.section("interfaces.vn300")
        if vn.get("kind", "serial") == "udp":
            with _device("interfaces.vn300.udp_port", vn.get("udp_port", 7510)):
                self.vn300 = UdpWriter(int(vn.get("udp_port", 7510)))
        else:
            with _device("interfaces.vn300.port", vn.get("port")):
                self.vn300 = PtyWriter(str(vn.get("port")))
        from services.sim.lidar_sim import UdpPacketSender

        ou = config.section("interfaces.ouster")
        self.lidar = UdpPacketSender(host=str(ou.get("host", "127.0.0.1")), lidar_port=int(ou.get("lidar_port", 7502)),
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
        elif channel in ("ouster_lidar", "ouster_imu"):
            if channel == "ouster_lidar":
                self.lidar.send_lidar([payload])
            else:
                self.lidar.send_imu(payload)
            self.counts["ouster"] += 1

    def close(self) -> None:
        for b in self.buses.values():
            b.shutdown()
        self.vn300.close()
        self.lidar.close()
        self.hub.stop()


class BusCommander:
    """The simulated car's actuator ECUs on its live CAN bus: the scenario's commander.

    `read(bus, stop)` (a thread) hands every frame received to `DvActuators` (undecodable or foreign frames
    are counted there, the last good demand stays); each engine step asks `__call__` for the demand. The brakes
    are held until the first command and whenever none came for `timeout_s` of simulated time (the car's own
    command timeout; counted), and the EBS (full brakes) follows DV_AS_State = EMERGENCY. `over`: the AS
    reported FINISHED or EMERGENCY and the car has been at rest for `rest_s`: the run is over whether or not
    the car reached the stop zone (the simulator's `done`). A car that is done runs on (`runs_on`) until then,
    at most `finish_s`: the run ends with the AS finished, not with a watchdog tripping as the simulator stops."""

    def __init__(self, params: VehicleParams, timeout_s: float = 0.5, rest_s: float = 1.0,
                 finish_s: float = 5.0) -> None:
        from services.sim.closed_loop import DvActuators

        self.actuators = DvActuators(params)
        self.timeout_ns, self.rest_ns = round(timeout_s * NS_PER_S), round(rest_s * NS_PER_S)
        self.finish_ns = round(finish_s * NS_PER_S)
        self._done_at: int | None = None
        self._lock = threading.Lock()
        self._seen = 0
        self._last_ns: int | None = None  # simulated time the newest command arrived by
        self._rest_since: int | None = None
        self._timed_out = False
        self.timeouts = 0
        self.over = False

    def on_frame(self, ident: int, data: bytes) -> None:
        with self._lock:
            self.actuators.on_frame(ident, data)

    def read(self, bus, stop: threading.Event) -> None:
        import can

        while not stop.is_set():
            try:
                msg = bus.recv(0.1)
            except (can.CanError, OSError, ValueError):  # the bus shut down (end of run)
                return
            if msg is not None and not (msg.is_error_frame or msg.is_remote_frame):
                self.on_frame(msg.arbitration_id, bytes(msg.data))

    def __call__(self, t_ns: int, st: VehicleState) -> Command:
        a = self.actuators
        with self._lock:
            frames, state, command = a.frames, a.as_state, a.command()
        if frames != self._seen:
            self._seen, self._last_ns, self._timed_out = frames, t_ns, False
        if self._last_ns is None or t_ns - self._last_ns > self.timeout_ns:
            if self._last_ns is not None and not self._timed_out:
                self._timed_out = True
                self.timeouts += 1
            command = Command(0.0, 0.0, a.p.brake_torque_max)
        at_rest = abs(st.vx) < 0.05 and abs(st.vy) < 0.05
        if at_rest and state in (AsState.FINISHED, AsState.EMERGENCY):
            self._rest_since = t_ns if self._rest_since is None else self._rest_since
            self.over = self.over or t_ns - self._rest_since >= self.rest_ns
        else:
            self._rest_since = None
        return command

    def runs_on(self, t_ns: int) -> bool:
        """Asked at each step once the car is done: go on until `over`, at most finish_s."""
        self._done_at = t_ns if self._done_at is None else self._done_at
        return not self.over and t_ns - self._done_at < self.finish_ns

    def progress(self) -> dict[str, float]:
        a = self.actuators
        return {"dv.frames": float(a.frames), "dv.bad": float(a.bad), "dv.as_state": float(a.as_state),
                "dv.timeouts": float(self.timeouts)}


class LiveSim:
    """A node-shell Source: runs the engine in real time until the car is done, then sets `stop`.

    clock = "sim" (the simulated-time mode, [runtime] clock): before the emissions of each `clock_period_ns` of
    simulated time it publishes `fsd/clock` (stamp = that instant), directly from this thread so that it leaves
    before them; the services take their receive stamps from it, so a simulator that cannot keep real time on
    a loaded machine changes no content. It still paces at `speed` where the CPU allows, but catches up at most
    `CATCH_UP_NS` after a stall instead of racing through the backlog. clock = "wall": paced in real time, and
    every lag shows in the services' receive stamps.
    """

    CATCH_UP_NS = 200_000_000

    def __init__(self, make_engine: Callable[[int], SimEngine], config, speed: float = 1.0,
                 can_stamps: str = "receive", clock: str = "wall", clock_period_ns: int = CLOCK_PERIOD_NS,
                 clock_file: str = "", commander: BusCommander | None = None, result_file: str = "") -> None:
        """`commander`: the car driven by the DV_* frames of its bus (else the truth driver); `result_file`:
        where the run's outcome goes as JSON at the end (`fsd run` reads it: done, sim time, laps, ...)."""
        if clock not in ("wall", "sim"):
            raise InputError(f"runtime.clock must be wall or sim, got {clock!r}")
        if not speed > 0 or clock_period_ns <= 0:
            raise InputError(f"sim.speed ({speed:g}) and the clock period ({clock_period_ns} ns) must be positive")
        self.make_engine, self.config, self.speed, self.can_stamps = make_engine, config, speed, can_stamps
        self.clock, self.clock_period_ns, self.clock_file = clock, int(clock_period_ns), clock_file
        self.commander, self.result_file = commander, result_file
        self.ended = ""
        self.engine: SimEngine | None = None
        self.transports: LiveTransports | None = None
        self.lag_ns = 0
        self.clock_ticks = 0
        self._rate = _RateWindow()

    def __call__(self, emit: Callable[..., None], stop: threading.Event) -> None:
        self.transports = transports = LiveTransports(self.config, self.can_stamps)
        simulated = transports.simulated_can_stamps
        sim_time = self.clock == "sim"
        period = self.clock_period_ns
        clock_key = keys.CLOCK.key()
        # The run starts at the next whole second after the engine is built, so that the simulated devices' GPS
        # time is the host's GPS time (building the engine takes a fraction of a second).
        epoch = (unix_to_gps_ns(time.time_ns()) // NS_PER_S + 2) * NS_PER_S
        self.engine = engine = self.make_engine(epoch)
        cmd = self.commander
        if cmd is not None:
            engine.runs_on = cmd.runs_on
        wait_ns = epoch - unix_to_gps_ns(time.time_ns())
        if wait_ns > 0:
            time.sleep(wait_ns / 1e9)
        real0 = time.monotonic_ns() - (unix_to_gps_ns(time.time_ns()) - epoch)  # real time of simulated epoch
        wall0 = real0  # the pacing anchor (moves with stalls in the simulated-time mode)
        speed = self.speed
        next_tick = epoch
        write = transports.write
        dcu = engine.dcu_receive_ns
        # the same clock values for this machine's services, ahead of the data (services/runtime/clock.py)
        fast_path = ClockFile(self.clock_file) if sim_time and self.clock_file else None
        # a sweep's packets leave together (1 us apart): one send loop for each such burst
        burst: list[bytes] = []
        lidar = transports.lidar
        if cmd is not None:
            threading.Thread(target=cmd.read, args=(transports.buses[DV_BUS], stop), name="dv-commands",
                             daemon=True).start()

        def flush() -> None:
            lidar.send_lidar(burst)
            transports.counts["ouster"] += len(burst)
            burst.clear()

        try:
            for e in engine.emissions():
                if stop.is_set():
                    self.ended = "stopped"
                    break
                if cmd is not None and cmd.over and not engine.scenario.done:
                    self.ended = "at rest, AS finished or emergency"
                    break
                t = e.t_ns
                now = time.monotonic_ns()
                behind = now - (wall0 + (t - epoch) / speed)  # > 0: behind the pace
                self.lag_ns = max(0, int(now - (real0 + (t - epoch) / speed)))  # behind real time
                if behind < -500_000:
                    if burst:
                        flush()
                    time.sleep(-behind / 1e9)
                elif sim_time and behind > self.CATCH_UP_NS:
                    wall0 += int(behind) - self.CATCH_UP_NS
                if sim_time and t >= next_tick:
                    if burst:
                        flush()
                    tick = next_tick + (t - next_tick) // period * period
                    next_tick = tick + period
                    if fast_path is not None:
                        fast_path.write(tick, time.monotonic_ns(), period)
                    emit(clock_key, Clock(header=Header(tick), period_ns=period, speed=speed), direct=True)
                    self.clock_ticks += 1
                    self._rate.add(time.monotonic_ns(), tick)
                channel = e.channel
                if channel == "ouster_lidar" and lidar is not None:
                    burst.append(e.payload)  # type: ignore[arg-type]
                    continue
                if burst:
                    flush()
                if isinstance(e.payload, Message):
                    emit(channel, e.payload)
                elif simulated and channel.startswith("can:"):
                    write(channel, e.payload, dcu(t) / NS_PER_S)
                else:
                    write(channel, e.payload)
            if burst:
                flush()
            self.ended = self.ended or ("done" if engine.scenario.done else
                                        "off course" if engine.scenario.off_course else "time limit")
            log.info("simulation finished (%s): %s", self.ended, self.transports.counts)
        finally:
            self.transports.close()
            self._write_result()
            if fast_path is not None:
                fast_path.close()
            stop.set()  # the run is over: the service exits 0, and `fsd run` ends

    def _write_result(self) -> None:
        if not self.result_file or self.engine is None:
            return
        sc = self.engine.scenario
        result = {"done": bool(sc.done), "ended": self.ended or "failed", "sim_s": round(sc.t_ns / 1e9, 3),
                  "laps": int(sc.line.laps_done(sc.driver.s)), "driver": "stack" if self.commander else "truth",
                  **({k: int(v) for k, v in self.commander.progress().items()} if self.commander else {})}
        try:
            Path(self.result_file).write_text(json.dumps(result))
        except OSError as e:
            log.warning("result not written to %s: %s", self.result_file, e)

    def progress(self) -> dict[str, float]:
        e = self.engine
        if e is None:
            return {}
        sc = e.scenario
        out = {"sim_s": sc.t_ns / 1e9, "lap": float(sc.line.laps_done(sc.driver.s)), "done": float(sc.done),
               "lag_ms": self.lag_ns / 1e6, "clock_sim": float(self.clock == "sim"),
               **{f"sent.{k}": float(v) for k, v in (self.transports.counts if self.transports else {}).items()}}
        if self.commander is not None:
            out.update(self.commander.progress())
        rate = self._rate.rate()
        if rate is not None:
            out["real_time_factor"] = round(rate, 3)
        return out


class _RateWindow:
    """Simulated seconds per wall second over the last ~2 s of clock ticks (thread-safe enough for health)."""

    def __init__(self, window_ns: int = 2 * NS_PER_S) -> None:
        self.window_ns = window_ns
        self._q: deque[tuple[int, int]] = deque()

    def add(self, wall_ns: int, sim_ns: int) -> None:
        q = self._q
        q.append((wall_ns, sim_ns))
        while len(q) > 2 and q[0][0] < wall_ns - self.window_ns:
            q.popleft()

    def rate(self) -> float | None:
        try:
            (w0, s0), (w1, s1) = self._q[0], self._q[-1]
        except IndexError:
            return None
        return (s1 - s0) / (w1 - w0) if w1 > w0 else None
