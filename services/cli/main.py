"""The `fsd` command line: one program, one verb per task (see README, "CLI reference")."""

from __future__ import annotations

import argparse
import sys

from services.cli import bench_cmds, calibrate_cmds, decode_cmds, run_cmd, service_cmds, transport_cmds
from services.pipeline import cli as pipeline_cli
from services.sim import cli as sim_cli
from services.slam import cli as slam_cli
from services.viewer import cli as viewer_cli


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="fsd",
        description="Sensor fusion for a Formula Student Driverless car: drivers, EKF, LiDAR, SLAM on Zenoh.",
    )
    sub = ap.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    run_cmd.register(sub)
    sim_cli.register(sub)
    pipeline_cli.register(sub)
    slam_cli.register(sub)
    viewer_cli.register(sub)
    calibrate_cmds.register(sub)
    _register_health(sub)
    service_cmds.register(sub)
    transport_cmds.register(sub)
    bench_cmds.register(sub)
    decode_cmds.register(sub)
    return ap


def _register_health(sub: argparse._SubParsersAction) -> None:
    from services.runtime import healthcheck

    p = sub.add_parser("health", help="exit 0 when the named services' liveliness tokens are up")
    healthcheck.add_arguments(p)
    p.set_defaults(func=healthcheck.run)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    except Exception as e:
        from services.runtime.carconfig import ConfigError

        if isinstance(e, (ConfigError, FileNotFoundError)):
            print(f"fsd: {e}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
