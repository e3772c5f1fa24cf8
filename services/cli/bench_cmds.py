"""`fsd bench NAME [options]`: run one benchmark (results are recorded in docs/benchmarks.md)."""

from __future__ import annotations

import argparse
import importlib

BENCHES = {
    "transport": "services.bench.transport",
    "gateway": "services.bench.gateway",
    "ins": "services.bench.ins",
    "lidar": "services.bench.lidar",
    "slam": "services.bench.slam",
    "estimator": "services.bench.estimator",
    "sim": "services.bench.sim",
    "recorder": "services.bench.recorder",
    "lidar_sim": "services.bench.lidar_sim",
    "recovery": "services.bench.recovery",
    "laptop": "services.bench.laptop",
    "stack": "services.bench.stack",
    "drive": "services.bench.drive",
}


def cmd_bench(args: argparse.Namespace) -> int:
    return int(importlib.import_module(BENCHES[args.name]).main(args.rest) or 0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench")
    p.add_argument("name", choices=sorted(BENCHES))
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options of that benchmark (see fsd bench NAME -h)")
    p.set_defaults(func=cmd_bench)
