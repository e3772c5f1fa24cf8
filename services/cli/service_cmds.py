"""CLI verbs that run services: up (supervisor), service (one service), process (a core over a recording)."""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import sys
import threading

from services import registry
from services.common.errors import InputError
from services.runtime import carconfig, zsession
from services.runtime import clock as runtime_clock


def cmd_service(args: argparse.Namespace) -> int:
    from services.runtime.node import Node, install_stop_signals

    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {args.name} %(levelname)s %(message)s")
    config = carconfig.load(args.config)
    # the process's clock ([runtime] clock), before the build: the service's sources take it when made
    clock = runtime_clock.install(runtime_clock.from_config(config))
    core, sources = registry.build(args.name, config)  # a bad config or track fails here, before Zenoh
    stop = threading.Event()
    install_stop_signals(stop)  # also while waiting for the router (which may start after this service)
    session = zsession.open_client(args.connect, stop=stop)
    clock.attach(session)
    logging.getLogger("fsd.clock").info("clock: %s", "simulated time (fsd/clock)" if clock.name == "sim"
                                        else "wall (host clock)")
    block = not args.drop and config.get("runtime.congestion", str, "block") == "block"
    node = Node(core, session, sources=sources, name=args.name, block=block, clock=clock)
    # what exists now (modules, config, DBC tables, the core) lives as long as the process: frozen, the
    # cyclic collector stops traversing it on every full collection (shorter pauses on the message path)
    gc.collect()
    gc.freeze()
    try:
        node.run_forever()  # raises why a worker or source thread died: exit 2 (bad input) or 1 (a bug)
    finally:
        session.close()
    _exit_at_once(0)
    return 0  # not reached


def _exit_at_once(code: int) -> None:
    """End the process now, once the node has stopped and the session is closed, without the interpreter's
    finalisation: native threads still alive then (zenoh's runtime, a transport's reader) that call back into
    Python during it are ended by a forced unwind, which their Rust frames do not pass on: the process aborted
    with "FATAL: exception not rethrown" (exit -6) after a complete run (seen once in `fsd run`'s simulator,
    2026-12-24). Everything the service writes is written by then; logs and stdio are flushed here."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def cmd_up(args: argparse.Namespace) -> int:
    from services.runtime.supervisor import Supervisor

    names = args.services or list(registry.DEFAULT_UP)
    unknown = [n for n in names if n not in registry.BUILDERS]
    if unknown:
        raise InputError(f"unknown service(s) {', '.join(unknown)}; known: {', '.join(registry.names())}")
    endpoint = zsession.endpoints(args.connect)[0]
    sup = Supervisor(names, endpoint=endpoint, start_router=not args.no_router, config_path=args.config,
                     log_dir=args.log_dir, status_file=args.status_file, router_config=args.router_config)
    return sup.run(show_table=not args.quiet, duration_s=args.duration)


def cmd_process(args: argparse.Namespace) -> int:
    from services.recorder.mcap_io import McapSink, read_records
    from services.runtime.harness import drive

    config = carconfig.load(args.config)
    core, _ = registry.build(args.service, config)
    n = 0
    with McapSink(args.output, compression=args.compression) as sink:
        for rec in drive(core, read_records(args.file)):
            sink.write(rec)
            n += 1
    print(json.dumps({"service": args.service, "outputs": n, "counts": dict(core.counts)}))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("up")
    p.add_argument("services", nargs="*", help=f"services to start (default: {' '.join(registry.DEFAULT_UP)})")
    p.add_argument("--connect", help="router endpoint to listen on / connect to")
    p.add_argument("--no-router", action="store_true", help="use an existing router")
    p.add_argument("--router-config", help="json5 router config (auth, ACL)")
    p.add_argument("--config", help="car config TOML (default deploy/car.toml)")
    p.add_argument("--log-dir", help="write each process's output to DIR/NAME.log")
    p.add_argument("--status-file", help="write the status table as JSON every poll")
    p.add_argument("--duration", type=float, help="stop everything after this many seconds")
    p.add_argument("--quiet", action="store_true", help="no status table")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("service")
    p.add_argument("name", choices=registry.names())
    p.add_argument("--connect")
    p.add_argument("--config")
    p.add_argument("--drop", action="store_true",
                   help="drop under congestion instead of blocking (the default blocks: lossless towards the car)")
    p.set_defaults(func=cmd_service)

    p = sub.add_parser("process")
    p.add_argument("service", choices=registry.names())
    p.add_argument("file")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--config")
    p.add_argument("--compression", default="zstd", choices=["none", "lz4", "zstd"])
    p.set_defaults(func=cmd_process)
