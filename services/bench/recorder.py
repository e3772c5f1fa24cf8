"""`fsd bench recorder`: how fast `fsd record` records losslessly (target >= 20,000 msg/s and >= 50 MB/s).

A publisher process floods pre-encoded messages (reliable, blocking congestion control) through a router into a
recorder process (`fsd record --count N`); the rate is counted by the recorder's own file: messages / (last
receive time - first receive time), and every message must be there with its payload byte-identical. The
reference in the same run is the publisher's own rate (`fsd replay --fast`): a recorder that keeps up records at
the rate the publisher manages to send (ratio ~1), since blocking congestion control slows the publisher to the
slowest link rather than dropping.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from schemas import Header, encode, keys
from schemas import messages as m
from services.recorder.mcap_io import McapSink, Record, read_records
from services.runtime import zsession

PY = sys.executable


def _source(path: str, n: int, size: int) -> None:
    """A recording of n messages on one key (CanFrame for small payloads, RawPacket of `size` bytes else)."""
    t0 = 1_400_000_000_000_000_000
    with McapSink(path, compression="none") as sink:
        for i in range(n):
            if size <= 64:
                key = keys.RAW_CAN.key(bus="vehicle")
                msg = m.CanFrame(header=Header(t0 + i * 1000, i, ""), bus="vehicle", arbitration_id=0x100, dlc=8,
                                 data=i.to_bytes(8, "little"), rx_time_ns=t0)
            else:
                key = keys.RAW_OUSTER_LIDAR.key()
                data = i.to_bytes(8, "little") + bytes(size - 8)
                msg = m.RawPacket(header=Header(t0 + i * 1000, i, ""), source="bench", data=data, rx_time_ns=t0)
            sink.write(Record(key, encode(msg), msg.header.stamp, msg.header.stamp, i))


def _case(endpoint: str, n: int, size: int, tmp: str) -> dict:
    src, out = os.path.join(tmp, f"src{size}.mcap"), os.path.join(tmp, f"out{size}.mcap")
    _source(src, n, size)
    rec = subprocess.Popen([PY, "-m", "services.cli.main", "record", "-o", out, "--connect", endpoint, "--count",
                            str(n), "--compression", "none", "fsd/raw/**"], stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL)
    s = zsession.open_client(endpoint)
    deadline = time.monotonic() + 30
    while not list(s.liveliness().get(keys.ALIVE_PATTERN, timeout=1.0)) and time.monotonic() < deadline:
        time.sleep(0.05)
    s.close()
    rep = subprocess.run([PY, "-m", "services.cli.main", "replay", "--fast", src, "--connect", endpoint],
                         check=True, capture_output=True, text=True, timeout=600)
    publisher = json.loads(rep.stdout.strip().splitlines()[-1])["msg_per_s"]
    rec.wait(timeout=600)
    got = list(read_records(out))
    want = {r.seq: r.payload for r in read_records(src)}
    lossless = len(got) == n and all(want.get(r.seq) == r.payload for r in got)
    t = np.array([r.log_time for r in got], dtype=np.int64)
    span = (t.max() - t.min()) / 1e9 if len(t) > 1 else float("nan")
    payload = sum(len(r.payload) for r in got)
    return {"payload_bytes": len(want[0]), "messages": n, "recorded": len(got), "lossless": lossless,
            "msg_per_s": round(len(got) / span, 1), "MB_per_s": round(payload / span / 1e6, 1),
            "publisher_msg_per_s": publisher, "ratio_to_publisher": round(len(got) / span / publisher, 2)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fsd bench recorder", description=__doc__)
    ap.add_argument("--small", type=int, default=200_000, help="count of 84-byte messages")
    ap.add_argument("--large", type=int, default=8_000, help="count of 12.6 KB messages (Ouster packets)")
    ap.add_argument("--json", action="store_true", help="print only the JSON result")
    args = ap.parse_args(argv)
    from services.bench.transport import _with_router

    with tempfile.TemporaryDirectory() as tmp:
        res = _with_router(lambda ep: {"small": _case(ep, args.small, 8, tmp), "large": _case(ep, args.large, 12608,
                                                                                               tmp)})
    if not args.json:
        print(f"{'case':<8}{'bytes':>8}{'messages':>10}{'lossless':>10}{'msg/s':>11}{'MB/s':>8}{'publisher msg/s':>17}")
        for k, r in res.items():
            print(f"{k:<8}{r['payload_bytes']:>8}{r['messages']:>10}{r['lossless']!s:>10}{r['msg_per_s']:>11}"
                  f"{r['MB_per_s']:>8}{r['publisher_msg_per_s']:>17}")
    print(json.dumps(res))
    return 0
