"""`fsd bench ins`: VN-300 packets per second through the parser alone, the ins core, and the core plus msgpack
encoding of its outputs, against the car's rate (800 IMU + 400 INS + 10 GNSS = 1,210 packets/s).

The input is simulated traffic from `services.sim.wire_vn300` (the project's three outputs, values varying
from a seeded generator, an ASCII reply every second), cut into fixed-size chunks as a serial read returns.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from schemas import encode
from schemas.messages import RawPacket
from services.common.timebase import NS_PER_S, SIM_EPOCH_NS
from services.ins.core import InsCore
from services.ins.sources import RAW_KEY
from services.ins.vn300_ascii import build_ascii
from services.ins.vn300_binary import Vn300Parser
from services.sim.wire_vn300 import GnssAntennaFix, Vn300Wire

CAR_RATE = 800 + 400 + 10


def traffic(seconds: float, seed: int = 0) -> tuple[bytes, int]:
    """-> (stream bytes, binary packets in it)."""
    rng = np.random.default_rng(seed)
    wire = Vn300Wire()
    lat0, lon0 = math.radians(48.0), math.radians(11.0)
    parts: list[bytes] = []
    n = 0
    for i in range(int(seconds * 800)):
        t = SIM_EPOCH_NS + i * NS_PER_S // 800
        a, w = rng.normal(0, 1, 3) + np.array([0.0, 0.0, 9.81]), rng.normal(0, 0.1, 3)
        parts.append(wire.imu(t, a, w, (2e-5, 1e-6, -4e-5)))
        n += 1
        lat, lon = lat0 + i * 1e-9, lon0 + i * 1e-9
        if i % 2 == 0:
            parts.append(wire.ins(t, lat, lon, 500.0, 0.1, 0.01, 0.0, (5.0, 1.0, 0.0), 0.03, 0.05))
            n += 1
        if i % 80 == 0:
            fix = GnssAntennaFix(t, lat, lon, 500.0, (5.0, 1.0, 0.0), (0.02, 0.02, 0.04))
            parts.append(wire.gnss(t, fix, fix, 0.1, 0.005))
            n += 1
        if i % 800 == 400:
            parts.append(build_ascii("VNRRG", ["75", "1", "1", "05", "0202", "0032"]))
    return b"".join(parts), n


def _chunks(data: bytes, size: int) -> list[bytes]:
    return [data[i : i + size] for i in range(0, len(data), size)]


def _time(fn, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench(seconds: float = 10.0, chunk: int = 512, repeat: int = 3) -> dict:
    t0 = time.perf_counter()
    data, n = traffic(seconds)
    t_wire = time.perf_counter() - t0
    chunks = _chunks(data, chunk)
    raws = [RawPacket(source="vn300:bench", data=c, rx_time_ns=i) for i, c in enumerate(chunks)]
    out_count = [0]

    def parser_only() -> None:
        p = Vn300Parser()
        got = sum(len(p.feed(c)) for c in chunks)
        assert p.stats.packets == n, (got, p.stats)

    def core(encode_out: bool) -> None:
        c = InsCore()
        k = 0
        for r in raws:
            for key, msg in c.handle(RAW_KEY, r):
                k += 1
                if encode_out:
                    encode(msg, key)
        out_count[0] = k
        assert c.counts["rejected"] == 0, dict(c.counts)

    rows = {"wire encode (sim)": t_wire}
    rows["parser"] = _time(parser_only, repeat)
    rows["core"] = _time(lambda: core(False), repeat)
    rows["core + msgpack"] = _time(lambda: core(True), repeat)
    res = {"seconds_of_traffic": seconds, "bytes": len(data), "packets": n, "chunk_bytes": chunk,
           "messages_out": out_count[0], "car_packets_per_s": CAR_RATE, "stages": {}}
    for name, dt in rows.items():
        res["stages"][name] = {
            "packets_per_s": round(n / dt),
            "messages_per_s": round(out_count[0] / dt) if name.startswith("core") else None,
            "x_car_rate": round(n / dt / CAR_RATE, 1),
            "cpu_share_at_car_rate": round(CAR_RATE / (n / dt), 4),
        }
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fsd bench ins", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of simulated VN-300 traffic")
    ap.add_argument("--chunk", type=int, default=512, help="bytes per read chunk")
    ap.add_argument("--quick", action="store_true", help="1 s of traffic, one repeat (a smoke run)")
    ap.add_argument("--json", help="also write the results to this file")
    args = ap.parse_args(argv)
    res = bench(1.0 if args.quick else args.seconds, args.chunk, 1 if args.quick else 3)
    print(f"{res['packets']} packets ({res['bytes']} bytes, {res['seconds_of_traffic']} s of car traffic), "
          f"{res['chunk_bytes']} B chunks, {res['messages_out']} messages out")
    print(f"{'stage':<20} {'packets/s':>10} {'msgs/s':>10} {'x car':>7} {'CPU @car':>9}")
    for name, r in res["stages"].items():
        msgs = "" if r["messages_per_s"] is None else str(r["messages_per_s"])
        print(f"{name:<20} {r['packets_per_s']:>10} {msgs:>10} {r['x_car_rate']:>7} "
              f"{100 * r['cpu_share_at_car_rate']:>8.1f}%")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0
