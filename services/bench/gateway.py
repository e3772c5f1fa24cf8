"""`fsd bench gateway`: CAN frames per second through the gateway, against the car's bus load.

Input: `--seconds` of simulated driving written by the simulator's CanWire (wheels, steering, brakes 100 Hz,
Correvit motion + info 250 Hz each, PPS + GNSS time 1 Hz: 802 frames/s from the DBC cycle times) with a
drifting receive clock. Stages, each timed over the same frames, single thread:
- decode: `CanDecoder.decode` alone (DBC check, CRC, counters, SI fields);
- core: `GatewayCore.handle` (CanFrame in -> typed message with a global stamp out, clock sync included);
- node path: what the node's worker adds around the core: msgpack-decode the CanFrame, core, encode outputs.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

from schemas import decode, encode
from services.common.timebase import NS_PER_S, SIM_EPOCH_NS
from services.gateway.core import GatewaySettings
from services.gateway.service import build_core
from services.runtime import carconfig
from services.sim.wire_can import CanWire

CAR_RATES_HZ = {"wheels": 100, "steering": 100, "brakes": 100, "correvit": 250}
CAR_FPS = sum(CAR_RATES_HZ.values()) + 250 + 2  # + Correvit_Info, PPS and GNSS_Time
DRIFT = 25e-6
OFFSET_NS = 1_700_000_000 * NS_PER_S


def make_frames(seconds: float, config: carconfig.CarConfig) -> list[tuple[str, object]]:
    from schemas import Header, keys
    from schemas.messages import CanFrame

    wire = CanWire(config)
    end = round(seconds * NS_PER_S)
    for s in range(int(seconds) + 1):
        wire.pps(s * NS_PER_S, SIM_EPOCH_NS + s * NS_PER_S)
    values = {"wheels": {"omega": [40.0, 40.5, 39.7, 40.2]}, "steering": {"angle": 0.05},
              "brakes": {"front": 1e6, "rear": 8e5}, "correvit": {"vx": 8.0, "vy": 0.2, "speed": 8.0025,
                                                                   "angle": 0.025}}
    for kind, hz in CAR_RATES_HZ.items():
        for t in range(0, end, NS_PER_S // hz):
            wire.measurement(kind, t, values[kind])
    out = []
    for i, f in enumerate(w for w in wire.drain() if w.t_ns < end):
        rx = round(SIM_EPOCH_NS + f.t_ns * (1 + DRIFT)) + OFFSET_NS
        key = keys.RAW_CAN.key(f.bus)
        out.append((key, CanFrame(header=Header(0, i, ""), bus=f.bus, arbitration_id=f.arbitration_id,
                                  is_extended=False, is_fd=False, dlc=len(f.data), data=f.data, rx_time_ns=rx)))
    return out


def _timed(fn: Callable[[], int]) -> tuple[float, int]:
    t0 = time.perf_counter()
    n_out = fn()
    return time.perf_counter() - t0, n_out


def run(seconds: float, repeat: int) -> list[dict]:
    config = carconfig.load()
    settings = GatewaySettings.from_config(config)
    frames = make_frames(seconds, config)
    payloads = [(k, encode(f, k)) for k, f in frames]
    rows = []

    def decode_only() -> int:
        core = build_core(settings)
        dec = core.decoder
        return sum(dec.decode(f.bus, f.arbitration_id, f.data, f.rx_time_ns, f.is_extended) is not None
                   for _, f in frames)

    def core_only() -> int:
        core = build_core(settings)
        return sum(len(core.handle(k, f)) for k, f in frames)

    def node_path() -> int:
        core = build_core(settings)
        n = 0
        for k, p in payloads:
            for okey, omsg in core.handle(k, decode(k, p)):
                encode(omsg, okey)
                n += 1
        return n

    for name, fn in (("decode", decode_only), ("core", core_only), ("node path", node_path)):
        best, n_out = min(_timed(fn) for _ in range(repeat))
        fps = len(frames) / best
        rows.append({"stage": name, "frames": len(frames), "outputs": n_out, "seconds": round(best, 4),
                     "frames_per_s": round(fps), "us_per_frame": round(best / len(frames) * 1e6, 2),
                     "x_car_load": round(fps / CAR_FPS, 1)})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fsd bench gateway", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated driving time (default 20 s)")
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = ap.parse_args(argv)
    rows = run(args.seconds, args.repeat)
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"car load: {CAR_FPS} frames/s (DBC cycle times; the brief's estimate: ~650)")
    print(f"{'stage':<10} {'frames':>7} {'outputs':>8} {'frames/s':>10} {'us/frame':>9} {'x car':>7}")
    for r in rows:
        print(f"{r['stage']:<10} {r['frames']:>7} {r['outputs']:>8} {r['frames_per_s']:>10} "
              f"{r['us_per_frame']:>9} {r['x_car_load']:>7}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
