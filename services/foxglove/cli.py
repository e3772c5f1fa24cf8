"""`fsd export foxglove RECORDING -o OUT` (the export verb's foxglove target; the verb: services/ros2/cli.py) and
`fsd foxglove` (the live keys through the Foxglove SDK's WebSocket server). Libraries are imported inside the
commands, so that `fsd --help` and the other verbs do not pay for them."""

from __future__ import annotations

import argparse
import json
import sys
import threading

from services.runtime import zsession

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765  # Foxglove's usual WebSocket port


def _progress(quiet: bool):  # type: ignore[no-untyped-def]
    return None if quiet else (lambda line: print(f"fsd export: {line}", file=sys.stderr, flush=True))


def cmd_export(args: argparse.Namespace) -> int:
    from services.foxglove.export import export_file
    from services.runtime import carconfig

    config = carconfig.load(args.config)
    res = export_file(args.recording, args.output, config, force=args.force, complete=args.complete,
                      progress=_progress(args.quiet))
    print(json.dumps(res.summary()), flush=True)
    return 0


def add_export_target(targets: argparse._SubParsersAction) -> None:
    p = targets.add_parser("foxglove", help="an MCAP file of Foxglove's schemas: opens in Foxglove with no setup",
                           description="A recording as an MCAP file of Foxglove's own schemas (transforms, poses, "
                                       "cone scenes, point clouds, GNSS fixes) and JSON numbers for the rest; log "
                                       "times are the header stamps (GPS ns).")
    p.add_argument("recording", help="an MCAP recording (fsd run / fsd record / fsd sim)")
    p.add_argument("-o", "--output", required=True, help="the Foxglove MCAP file to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--complete", action="store_true",
                   help="first run offline the stages whose outputs the recording lacks (as fsd eval does)")
    p.add_argument("--config", help="car config TOML (mountings, the body's height)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_export)


def cmd_live(args: argparse.Namespace) -> int:
    from services.runtime.node import install_stop_signals

    stop = threading.Event()
    install_stop_signals(stop)
    session = zsession.open_client(args.connect, timeout_s=args.connect_timeout, stop=stop, user=args.user,
                                   password=args.password, tls_ca=args.tls_ca)
    try:
        from services.foxglove.live import serve
        from services.runtime import carconfig

        stats = serve(session, carconfig.load(args.config), stop, host=args.host, port=args.port,
                      duration=args.duration, on_ready=lambda url: print(f"foxglove: {url}", flush=True))
    finally:
        session.close()
    print(json.dumps(stats), flush=True)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("foxglove")
    p.add_argument("--connect", help=f"Zenoh endpoint (default ${zsession.ENV_CONNECT} or {zsession.DEFAULT_ENDPOINT})")
    zsession.add_login_args(p)
    p.add_argument("--connect-timeout", type=float, default=zsession.CLI_TIMEOUT_S,
                   help=f"give up connecting after this many seconds (default {zsession.CLI_TIMEOUT_S:g})")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"address the WebSocket server binds to (default {DEFAULT_HOST}: this machine only)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"WebSocket port (default {DEFAULT_PORT}; 0: free)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--config", help="car config TOML (mountings, the body's height)")
    p.set_defaults(func=cmd_live)
