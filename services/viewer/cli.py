"""`fsd view`: the live viewer (Zenoh) or a recording, into the rerun viewer, its web viewer, or an .rrd file."""

from __future__ import annotations

import argparse
import json
import sys
import threading
from typing import TYPE_CHECKING

from services.runtime import zsession
from services.runtime.node import install_stop_signals
from services.viewer import ViewerError

if TYPE_CHECKING:
    import zenoh

    from services.viewer.output import Output, WebServer
    from services.viewer.scene import Scene


def _lidar_mount(config: str | None):
    from services.runtime import carconfig

    try:
        mount = carconfig.load(config).mounting("lidar")
    except (carconfig.ConfigError, KeyError):
        return None
    return mount.rotation, mount.xyz


def cmd_view(args: argparse.Namespace) -> int:
    stop = threading.Event()
    install_stop_signals(stop)
    # live: the session first, so that no router (or refused credentials) fails before rerun's slow import
    session = None if args.recording else zsession.open_client(
        args.connect, timeout_s=zsession.CLI_TIMEOUT_S, stop=stop, user=args.user, password=args.password,
        tls_ca=args.tls_ca)
    try:
        return _view(args, session, stop)
    finally:
        if session is not None:
            session.close()


def _view(args: argparse.Namespace, session: zenoh.Session | None, stop: threading.Event) -> int:
    # rerun is imported here, not at CLI start: every `fsd` process would pay for it otherwise
    from services.viewer.output import Output, has_display, spawn_native, start_web
    from services.viewer.scene import Scene, SceneConfig

    web: WebServer | None = None
    urls: list[str] = []
    want_web = args.web or (not args.save and not args.spawn and not has_display())
    if want_web and not args.web:
        print("no display: serving the web viewer instead (use --save for a file only)", file=sys.stderr)
    try:
        if want_web:
            web = start_web(args.grpc_port, args.web_port)
            urls.append(web.grpc_url)
            print(f"web viewer: {web.url}", flush=True)
        if args.spawn or not (want_web or args.save):
            urls.append(spawn_native(args.viewer_port))
        scene = Scene(SceneConfig(state_hz=args.state_hz, lidar_max_points=args.lidar_points,
                                  lidar_mount=_lidar_mount(args.config)))
        out = Output(save=args.save, grpc_urls=urls, log_time=args.recording is None)
        try:
            summary = _run(args, session, scene, out, stop)
        finally:
            out.close()
        print(json.dumps(summary), flush=True)
        if web is not None and args.recording and not stop.is_set():
            print("recording shown; serving until Ctrl-C", file=sys.stderr, flush=True)
            stop.wait()
    except ViewerError as e:
        print(f"fsd view: {e}", file=sys.stderr)
        return 2
    finally:
        if web is not None:
            web.stop()
    return 0


def _run(args: argparse.Namespace, session: zenoh.Session | None, scene: Scene, out: Output,
         stop: threading.Event) -> dict:
    if session is None:
        from services.viewer.recording import view_recording

        records = view_recording(args.recording, scene, out, stop)
        live: dict = {"records": records}
    else:
        from services.viewer.live import LiveFeed, view_live

        st = view_live(LiveFeed(session), scene, out, stop, count=args.count, duration=args.duration)
        live = {"received": st.received, "dropped": st.dropped, "shown": st.shown}
    s = scene.stats
    return {**live, "rejected": s.rejected, "unknown_key": s.unknown_key, "decimated": s.decimated,
            "no_pose": s.no_pose, "unsynced": s.unsynced, "logged": out.logged}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view")
    p.add_argument("recording", nargs="?", help="an MCAP recording to show instead of the live Zenoh keys")
    p.add_argument("--connect", help=f"Zenoh endpoint (default ${zsession.ENV_CONNECT} or {zsession.DEFAULT_ENDPOINT})")
    zsession.add_login_args(p)
    p.add_argument("--save", metavar="OUT.rrd", help="write the view to an .rrd file (alone: no viewer, headless)")
    p.add_argument("--web", action="store_true", help="serve rerun's web viewer on 127.0.0.1 and print its URL")
    p.add_argument("--spawn", action="store_true", help="also start the native viewer when --save or --web is given")
    p.add_argument("--web-port", type=int, default=9090, help="web viewer HTTP port (default 9090)")
    p.add_argument("--grpc-port", type=int, default=9877, help="gRPC port of the web viewer's server (default 9877)")
    p.add_argument("--viewer-port", type=int, default=None, help="gRPC port of a spawned native viewer (default: free)")
    p.add_argument("--count", type=int, help="live: stop after this many samples")
    p.add_argument("--duration", type=float, help="live: stop after this many seconds")
    p.add_argument("--state-hz", type=float, default=50.0, help="most states per second logged (default 50)")
    p.add_argument("--lidar-points", type=int, default=4000, help="most LiDAR points per scan (default 4000)")
    p.add_argument("--config", help="car config (LiDAR mounting for clouds in the sensor frame)")
    p.set_defaults(func=cmd_view)


def main(argv: list[str] | None = None) -> int:
    """`python -m services.viewer.cli view ...`: the verb on its own (tests; before it is wired into `fsd`)."""
    parser = argparse.ArgumentParser(prog="fsd")
    register(parser.add_subparsers(dest="verb", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
