"""The two hosts' programs for test_two_hosts.py, each run inside its network namespace:

    python -m tests.laptop.roles car ENDPOINT PASSWORD          publish fsd/state as the estimator, until killed
    python -m tests.laptop.roles laptop ENDPOINT PASSWORD CA N  receive N states as the laptop, print them, exit 0
"""

from __future__ import annotations

import json
import sys
import time

import zenoh

from schemas import keys, peek_header
from schemas.messages import VehicleState
from services.runtime import zsession


def car(endpoint: str, password: str) -> int:
    from schemas import encode
    from schemas.codec import Header

    s = zsession.open_client(endpoint, timeout_s=10.0, user="estimator", password=password)
    pub = s.declare_publisher(keys.STATE.key(), congestion_control=zenoh.CongestionControl.BLOCK,
                              priority=getattr(zenoh.Priority, keys.priority_for(keys.STATE.key())))
    msg = VehicleState()
    seq = 0
    while True:
        seq += 1
        msg.header = Header(stamp=time.time_ns(), seq=seq)
        pub.put(encode(msg, keys.STATE.key()))
        time.sleep(0.01)


def laptop(endpoint: str, password: str, ca: str, n: int) -> int:
    cfg = zsession.make_config("client", connect=[endpoint], user="laptop", password=password, tls_ca=ca)
    cfg.insert_json5("connect/timeout_ms", "10000")
    s = zenoh.open(cfg)
    sub = s.declare_subscriber(keys.STATE.key(), zenoh.handlers.FifoChannel(1024))
    seqs = []
    deadline = time.monotonic() + 20.0
    while len(seqs) < n and time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.01)
            continue
        seqs.append(peek_header(sample.payload.to_bytes()).seq)
    print(json.dumps({"states": len(seqs), "seqs": seqs[:5]}), flush=True)
    s.close()
    return 0 if len(seqs) >= n else 1


if __name__ == "__main__":
    role, *rest = sys.argv[1:]
    if role == "car":
        raise SystemExit(car(*rest))
    raise SystemExit(laptop(rest[0], rest[1], rest[2], int(rest[3])))
