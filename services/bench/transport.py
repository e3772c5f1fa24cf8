"""`fsd bench transport`: Zenoh latency and throughput between two processes, raw UDP as the reference.

Latency is one-way: the sender writes CLOCK_MONOTONIC (system-wide on Linux) into the first 8 bytes, the
receiver subtracts it on arrival. Messages are paced (not a flood) so that latency is not queueing delay.
Throughput is a blocking, reliable flood; for UDP a 2 MB message is sent as 64 KB datagrams (UDP's limit),
which is what any UDP transport of such payloads would have to do.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import socket
import struct
import sys
import time

import numpy as np

from services.runtime import zsession

KEY = "fsd/bench/transport"
UDP_CHUNK = 65_000


def _stats(lat_ns: list[int]) -> dict[str, float]:
    a = np.asarray(lat_ns, float) / 1e3
    return {"p50_us": round(float(np.percentile(a, 50)), 1), "p99_us": round(float(np.percentile(a, 99)), 1),
            "n": len(lat_ns)}


# --- zenoh ----------------------------------------------------------------------------------------------------
def _zenoh_receiver(endpoint: str, n: int, ready, out) -> None:
    import threading

    import zenoh

    s = zsession.open_client(endpoint)
    lat: list[int] = []
    first_last = [0, 0]
    done = threading.Event()

    def on(sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        b = sample.payload.to_bytes()
        (sent,) = struct.unpack_from("<q", b)
        if not lat:
            first_last[0] = now
        lat.append(now - sent)
        first_last[1] = now
        if len(lat) >= n:
            done.set()

    s.declare_subscriber(KEY, on)
    ready.set()
    done.wait(120)
    s.close()
    out.put({"lat": lat, "last_ns": first_last[1]})


def _zenoh_run(endpoint: str, size: int, n: int, pace_s: float) -> dict:
    import zenoh

    ctx = mp.get_context("spawn")
    ready, out = ctx.Event(), ctx.Queue()
    p = ctx.Process(target=_zenoh_receiver, args=(endpoint, n, ready, out))
    p.start()
    ready.wait(30)
    s = zsession.open_client(endpoint)
    pub = s.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK,
                              reliability=zenoh.Reliability.RELIABLE)
    time.sleep(0.5)  # let the subscription propagate through the router before the first sample
    body = bytearray(size)
    t0 = time.monotonic_ns()
    for _ in range(n):
        struct.pack_into("<q", body, 0, time.monotonic_ns())
        pub.put(bytes(body))
        if pace_s:
            time.sleep(pace_s)
    res = out.get(timeout=120)
    p.join(10)
    s.close()
    # throughput: from the first send to the last arrival (both CLOCK_MONOTONIC)
    return {"lat": res["lat"], "span_s": (res["last_ns"] - t0) / 1e9}


# --- udp ------------------------------------------------------------------------------------------------------
def _udp_receiver(port_q, n: int, size: int, out) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 << 20)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    port_q.put(sock.getsockname()[1])
    chunks = max(1, -(-size // UDP_CHUNK))
    lat: list[int] = []
    got = 0
    last = 0
    try:
        while len(lat) < n:
            b = sock.recv(UDP_CHUNK + 64)
            now = time.monotonic_ns()
            got += 1
            if got % chunks == 0:  # last chunk of a message carries the send time
                (sent,) = struct.unpack_from("<q", b)
                last = now
                lat.append(now - sent)
    except TimeoutError:
        pass
    out.put({"lat": lat, "last_ns": last})


def _udp_run(size: int, n: int, pace_s: float) -> dict:
    ctx = mp.get_context("spawn")
    port_q, out = ctx.Queue(), ctx.Queue()
    p = ctx.Process(target=_udp_receiver, args=(port_q, n, size, out))
    p.start()
    port = port_q.get(timeout=30)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 32 << 20)
    chunks = max(1, -(-size // UDP_CHUNK))
    chunk = bytearray(min(size, UDP_CHUNK))
    t0 = time.monotonic_ns()
    for _ in range(n):
        for c in range(chunks):
            if c == chunks - 1:
                struct.pack_into("<q", chunk, 0, time.monotonic_ns())
            sock.sendto(chunk, ("127.0.0.1", port))
        # UDP has no flow control: pace floods of large messages so the receive buffer is not overrun
        if pace_s or chunks > 1:
            time.sleep(pace_s or 0.0005)
    res = out.get(timeout=120)
    p.join(10)
    return {"lat": res["lat"], "span_s": (res["last_ns"] - t0) / 1e9}


def _with_router(fn):
    """Start a private router on a free loopback port for the benchmark."""
    import subprocess

    from services.runtime.loopback import free_port, port_open

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "services.runtime.router", "--listen", ep],
                            stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not port_open(port):
            time.sleep(0.05)
        return fn(ep)
    finally:
        proc.terminate()
        proc.wait(5)


def bench(quick: bool = False) -> dict:
    cases = [("100 B", 100, 2000 if not quick else 300, 5000 if not quick else 1000),
             ("2 MB", 2 << 20, 100 if not quick else 20, 200 if not quick else 30)]

    def go(ep: str) -> dict:
        results = {}
        for name, size, n_lat, n_tp in cases:
            print(f"  {name}: zenoh latency ...", file=sys.stderr, flush=True)
            zl = _zenoh_run(ep, size, n_lat, pace_s=0.002 if size < 10_000 else 0.02)
            print(f"  {name}: zenoh throughput ...", file=sys.stderr, flush=True)
            zt = _zenoh_run(ep, size, n_tp, pace_s=0.0)
            print(f"  {name}: udp ...", file=sys.stderr, flush=True)
            ul = _udp_run(size, n_lat, pace_s=0.002 if size < 10_000 else 0.02)
            ut = _udp_run(size, n_tp, pace_s=0.0)
            results[name] = {
                "zenoh_latency": _stats(zl["lat"]),
                "udp_latency": _stats(ul["lat"]),
                "zenoh_msgs_per_s": round(len(zt["lat"]) / zt["span_s"], 1) if zt["span_s"] else None,
                "udp_msgs_per_s": round(len(ut["lat"]) / ut["span_s"], 1) if ut["span_s"] else None,
                "udp_delivered": f"{len(ut['lat'])}/{n_tp}",
            }
            r = results[name]
            r["zenoh_MB_per_s"] = round(r["zenoh_msgs_per_s"] * size / 1e6, 1) if r["zenoh_msgs_per_s"] else None
            r["udp_MB_per_s"] = round(r["udp_msgs_per_s"] * size / 1e6, 1) if r["udp_msgs_per_s"] else None
            r["latency_p50_ratio_zenoh_over_udp"] = round(
                r["zenoh_latency"]["p50_us"] / max(r["udp_latency"]["p50_us"], 1e-3), 2)
        return results

    return {"transport": _with_router(go), "codec": codec_costs(quick)}


def representative(cls: type) -> object:
    """One message of a type at a realistic size (a 64x1024 sweep, 20 cones, a 300-cone map, 8-byte CAN)."""
    from schemas import Header

    rows = {"PointCloud": 65536, "Cones": 20, "ConeMap": 300}.get(cls.__name__, 0)
    rng = np.random.default_rng(0)
    values = {}
    for name, kind in cls.kinds():
        v = kind.default()
        if isinstance(v, np.ndarray):
            shape = tuple(rows if s == 0 else s for s in v.shape) if v.size == 0 else v.shape
            v = (rng.random(shape) * 10).astype(v.dtype)
        elif isinstance(v, bytes):
            v = bytes(12608 if cls.__name__ == "RawPacket" else 8)
        values[name] = v
    if cls.__name__ == "CanFrame":
        values["dlc"] = 8
    return cls(header=Header(1, 0, ""), **values)


def codec_costs(quick: bool = False) -> dict[str, dict[str, float]]:
    """Encode and decode cost (microseconds) of one representative message of every type."""
    from schemas import decode, encode, keys

    out: dict[str, dict[str, float]] = {}
    for stream in keys.STREAMS:
        cls = stream.type
        if cls.__name__ in out:
            continue
        key = stream.key(**{c[1:-1]: "1" for c in stream.template.split("/") if c.startswith("{")})
        msg = representative(cls)
        payload = encode(msg, key)
        n = max(20, int((2000 if not quick else 200) / max(1, len(payload) // 20_000)))
        t0 = time.perf_counter()
        for _ in range(n):
            encode(msg, key)
        t1 = time.perf_counter()
        for _ in range(n):
            decode(key, payload)
        t2 = time.perf_counter()
        out[cls.__name__] = {"bytes": len(payload), "encode_us": round((t1 - t0) / n * 1e6, 2),
                             "decode_us": round((t2 - t1) / n * 1e6, 2)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fsd bench transport", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer messages (a smoke run)")
    ap.add_argument("--json", help="also write the results to this file")
    args = ap.parse_args(argv)
    res = bench(args.quick)
    print(json.dumps(res, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0
