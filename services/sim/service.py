"""`fsd service sim`: the live simulated car as a service ([sim] in the car config picks the scenario).

[sim] driver = "truth" (the reference driver on its line, default) | "stack": the car driven by the DV_* frames
on its vehicle bus (services/sim/live.py BusCommander; `fsd run --mission M`). [sim] result_file: the run's
outcome as JSON at the end (done, sim time, laps; `fsd run` sets one in its run folder)."""

from __future__ import annotations

from collections.abc import Sequence

from services.runtime.carconfig import CarConfig, ConfigError
from services.runtime.clock import file_from_config, mode_from_config
from services.runtime.core import ServiceCore
from services.runtime.node import Source
from services.sim.faults import FaultPlan


class SimCore(ServiceCore):
    """No inputs: the simulator only produces. Health details carry its progress."""

    name = "sim"

    def __init__(self, live) -> None:
        super().__init__()
        self.live = live

    def details(self) -> dict[str, float]:
        return self.live.progress()


def build(config: CarConfig) -> tuple[ServiceCore, Sequence[Source]]:
    from services.sim.cli import load_track
    from services.sim.engine import SimEngine
    from services.sim.live import CAN_STAMPS, DRIVERS, DV_BUS, BusCommander, LiveSim
    from services.sim.vehicle import VehicleParams

    track_spec = config.get("sim.track", str, "autocross")
    laps = config.get("sim.laps", int, 0) or None
    seed = config.get("sim.seed", int, 0)
    lidar = config.get("sim.lidar", bool, True)
    faults = config.get("sim.faults", list, [])
    speed = config.get("sim.speed", float, 1.0)
    can_stamps = config.get("sim.can_stamps", str, "receive")
    clock = mode_from_config(config)  # "sim": publish fsd/clock, the services' time base
    clock_file = file_from_config(config)  # and this machine's fast path of it
    driver = config.get("sim.driver", str, "truth")
    result_file = config.get("sim.result_file", str, "")

    # a bad track or fault spec fails the service here, before Zenoh, in one line (not in the source thread)
    track = load_track(track_spec, laps)
    FaultPlan.parse(faults, seed)
    if can_stamps not in CAN_STAMPS:
        raise ConfigError("sim.can_stamps", f"expected one of {CAN_STAMPS}, got {can_stamps!r}")
    if driver not in DRIVERS:
        raise ConfigError("sim.driver", f"expected one of {DRIVERS}, got {driver!r}")
    if driver == "stack" and DV_BUS not in config.section("interfaces.can"):
        raise ConfigError("sim.driver", f"stack: the car's commands come on [interfaces.can.{DV_BUS}], not configured")
    commander = BusCommander(VehicleParams()) if driver == "stack" else None

    def make_engine(epoch_ns: int) -> SimEngine:
        return SimEngine(config, track, seed=seed, lidar=lidar,
                         faults=FaultPlan.parse(faults, seed), epoch_ns=epoch_ns, commander=commander)

    live = LiveSim(make_engine, config, speed=speed, can_stamps=can_stamps, clock=clock, clock_file=clock_file,
                   commander=commander, result_file=result_file)
    return SimCore(live), [live]
