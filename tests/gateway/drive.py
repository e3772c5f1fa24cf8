"""A simulated drive on the car's buses: truth values, CanWire frames, and a drifting, jittery receive clock."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from schemas import Header, keys
from schemas.messages import CanFrame
from services.common.timebase import NS_PER_S, SIM_EPOCH_NS
from services.runtime import carconfig
from services.sim.wire_can import CanWire, WireFrame

OFFSET_NS = -1_700_000_000 * NS_PER_S  # global - receive clock
DRIFT_PPM = 25.0
LATENCY_NS = 200_000  # measurement -> frame received (mean), the gateway's configured latency
JITTER_NS = 100_000  # 1 sigma


def config(**overrides: object) -> carconfig.CarConfig:
    return carconfig.load(overrides={"services.gateway.pps_latency_ms": LATENCY_NS / 1e6, **overrides})


def truth(t_s: float) -> dict[str, dict]:
    """Smooth signals, SI, inside every DBC range."""
    w = 40.0 + 10.0 * math.sin(0.7 * t_s)
    vx, vy = 8.0 + 2.0 * math.sin(0.3 * t_s), 0.3 * math.sin(1.1 * t_s)
    return {
        "wheels": {"omega": [w, w + 0.5, w - 0.3, w + 0.2]},
        "steering": {"angle": 0.3 * math.sin(0.9 * t_s)},
        "brakes": {"front": 2e6 * max(0.0, math.sin(0.5 * t_s)), "rear": 1.5e6 * max(0.0, math.sin(0.5 * t_s))},
        "correvit": {"vx": vx, "vy": vy, "speed": math.hypot(vx, vy), "angle": math.atan2(vy, vx)},
    }


RATES_HZ = {"wheels": 100, "steering": 100, "brakes": 100, "correvit": 250}


@dataclass
class Drive:
    """Frames of `seconds` of driving; `measured[(kind, global stamp)]` = the truth values sent."""

    seconds: float = 6.0
    seed: int = 1
    frames: list[WireFrame] = field(default_factory=list)
    measured: dict[tuple[str, int], dict] = field(default_factory=dict)

    def __post_init__(self) -> None:
        wire = CanWire(config(), seed=self.seed)
        end = round(self.seconds * NS_PER_S)
        for s in range(int(self.seconds) + 1):
            wire.pps(s * NS_PER_S, SIM_EPOCH_NS + s * NS_PER_S)
        for kind, hz in RATES_HZ.items():
            for t in range(0, end, NS_PER_S // hz):
                values = truth(t / NS_PER_S)[kind]
                wire.measurement(kind, t, values)
                self.measured[(kind, SIM_EPOCH_NS + t)] = values
        self.frames = [f for f in wire.drain() if f.t_ns < end]


def rx_time(t_ns: int, rng: np.random.Generator) -> int:
    """Receive clock reading when a frame put on the bus at sim time t_ns arrives."""
    gps = SIM_EPOCH_NS + t_ns + LATENCY_NS + rng.normal(0.0, JITTER_NS)
    return round(gps - OFFSET_NS + DRIFT_PPM * 1e-6 * (gps - SIM_EPOCH_NS))


def can_frames(frames: list[WireFrame], seed: int = 7) -> list[tuple[str, CanFrame]]:
    """(key, CanFrame) as a source emits them (stamp 0, seq per key)."""
    rng = np.random.default_rng(seed)
    seq: dict[str, int] = {}
    out = []
    for f in frames:
        key = keys.RAW_CAN.key(f.bus)
        n = seq[key] = seq.get(key, -1) + 1
        out.append((key, raw(f.bus, f.arbitration_id, f.data, rx_time(f.t_ns, rng), n)))
    return out


def raw(bus: str, ident: int, data: bytes, rx: int, seq: int = 0) -> CanFrame:
    return CanFrame(header=Header(0, seq, ""), bus=bus, arbitration_id=ident, is_extended=ident > 0x7FF,
                    is_fd=False, dlc=len(data), data=data, rx_time_ns=rx)
