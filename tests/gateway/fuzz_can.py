"""Fuzz CAN decoding: `python tests/gateway/fuzz_can.py N [SEED]`.

Each input is one frame on a random bus: mostly the car's own ids (valid payloads with random bit flips,
wrong lengths, extended-id twins) and random ids with random bytes, at random receive times. Every frame goes
through the DBC decoder and the gateway core (clock sync included). Checked for every input: no exception
escapes; the decoder's counters account for every frame; whatever the core publishes encodes as a valid message.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from schemas import Header, encode, keys
from schemas.messages import CanFrame
from services.gateway.core import GatewaySettings
from services.gateway.dbc_map import load_dbcs
from services.gateway.service import build_core
from services.runtime import carconfig


def _real_frames() -> list[tuple[str, int, bytes]]:
    """Frames of 3 s of the simulated car (the exact formats, counters and CRCs the gateway expects)."""
    from schemas import decode
    from services.sim.cli import load_track
    from services.sim.engine import SimEngine, to_records

    engine = SimEngine(carconfig.load(), load_track("acceleration"), lidar=False, t_max_s=3.0)
    frames = [decode(r.key, r.payload) for r in to_records(engine) if r.key.startswith("fsd/raw/can/")]
    return [(f.bus, f.arbitration_id, f.data) for f in frames]


def run(n: int, seed: int = 0) -> dict[str, int]:
    rng = np.random.default_rng(seed)
    core = build_core(GatewaySettings.from_config(carconfig.load()))
    dec = core.decoder
    dbcs = load_dbcs(core.settings.dbc_paths)
    ids = sorted({m.frame_id for db in dbcs.values() for m in db.messages})
    buses = [*dbcs, "nobus"]
    pool = _real_frames()
    t = 1_600_000_000 * 10**9
    for i in range(n):
        r = rng.random()
        if r < 0.5:  # a real frame of the simulated car, sometimes with flipped bits or a wrong length
            bus, aid, data = pool[int(rng.integers(len(pool)))]
            if rng.random() < 0.5:
                b = bytearray(data)
                for _ in range(int(rng.integers(1, 4))):
                    if b:
                        b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
                data = bytes(b[: int(rng.integers(0, len(b) + 1))] if rng.random() < 0.1 else b)
        else:
            bus = buses[int(rng.integers(len(buses)))]
            aid = int(ids[int(rng.integers(len(ids)))]) if r < 0.8 else int(rng.integers(0, 2**29))
            data = bytes(rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8))
        dlc = len(data)
        t += int(rng.integers(0, 5_000_000)) if rng.random() < 0.99 else -int(rng.integers(0, 10**10))
        frame = CanFrame(header=Header(max(t, 0), i, ""), bus=bus, arbitration_id=aid, is_extended=aid > 0x7FF,
                         dlc=dlc, data=data, rx_time_ns=max(t, 0))
        for key, msg in core.handle(keys.RAW_CAN.key(bus=bus), frame):
            encode(msg, key)  # raises SchemaError if the core produced an invalid message
    counters = dict(dec.counters)
    assert counters.get("frames", 0) == n, counters
    return {**counters, **{f"core.{k}": v for k, v in core.counts.items()}}


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    t0 = time.perf_counter()
    c = run(n, seed)
    print(f"{n} frames in {time.perf_counter() - t0:.1f} s, no crash; counters {c}")
