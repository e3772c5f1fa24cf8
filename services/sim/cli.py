"""`fsd sim`: the simulated car as fast as possible, straight into a recording of raw streams plus truth."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

from services.sim.track import DISCIPLINES, Track, TrackError


def load_track(spec: str, laps: int | None = None) -> Track:
    """A built-in track by name, or a cone CSV file (FS simulator format); a bad one raises a TrackError (or
    TrackFormatError) naming it."""
    from services.sim.track_builtin import BUILTIN, builtin_track

    if laps is not None and laps < 1:
        raise TrackError(f"track {spec}: laps must be >= 1, got {laps}")
    if spec in BUILTIN:
        track = builtin_track(spec)
        if laps is not None:
            track.laps = laps
        return track
    if Path(spec).is_file():
        from services.sim.track_csv import load_track_csv

        return load_track_csv(spec, laps=laps)
    what = "a folder, not a cone CSV file" if Path(spec).exists() else "no built-in track or file"
    raise TrackError(f"track {spec}: {what} (built-in: {', '.join(sorted(BUILTIN))})")


def _count(text: str) -> int:
    """A non-negative integer argument (else argparse's usage error, exit 2)."""
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return int(text)


def add_scenario_args(p: argparse.ArgumentParser, default_track: str = "trackdrive") -> None:
    p.add_argument("--track", default=default_track,
                   help=f"built-in ({', '.join(DISCIPLINES)}) or a cone CSV file (default {default_track})")
    p.add_argument("--laps", type=int, help="laps to drive (default: the discipline's)")
    p.add_argument("--seed", type=_count, default=0, help="noise seed, >= 0 (same seed, same run)")
    p.add_argument("--no-lidar", action="store_true", help="leave the LiDAR out")
    p.add_argument("--fault", action="append", default=[], metavar="KIND:TARGET:ARGS",
                   help="inject a fault (repeatable), e.g. outage:gnss:60:10, jump:gnss1:30:10, delay:all:0.05, "
                        "duplicate:fsd/raw/can:0.01, clockjump:dcu:40:0.5 (see services/sim/faults.py)")
    p.add_argument("--config", help="car config TOML")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="car-config override (dotted key, repeatable; VALUE as JSON where it parses), e.g. "
                        "--set sim.noise.gnss.profile=rtk --set services.estimator.noise.gnss.profile=rtk")


DRIVERS = ("stack", "truth")
DRIVER_HELP = ("stack (default): the product's planner and control drive on the services' own perception, the "
               "track's discipline the mission unless --mission; truth: the simulator's reference driver on its "
               "line (the default with --no-lidar, as the stack drives on the SLAM map)")


def resolve_driver(driver: str | None, mission: str | None, no_lidar: bool, track: Track) -> tuple[str, str | None]:
    """(driver, the stack's mission or None) of `fsd sim` / `fsd run`: the stack unless --driver truth, or
    --no-lidar without --driver or --mission (the stack drives on the SLAM map, the LiDAR's)."""
    from services.common.errors import InputError
    from services.sim.closed_loop import DRIVEN

    if driver is None:
        driver = "truth" if no_lidar and not mission else "stack"
    if driver == "truth":
        return "truth", None
    if no_lidar:
        raise InputError("--driver stack and --mission need the LiDAR: the planner drives on the SLAM map "
                         "(--driver truth drives without it)")
    mission = mission or track.discipline
    if mission not in DRIVEN:
        raise InputError(f"mission {mission!r} is not driven by the stack yet ({', '.join(DRIVEN)})")
    return "stack", mission


def build_engine(args: argparse.Namespace, track: Track):
    from services.runtime import carconfig
    from services.sim.engine import SimEngine
    from services.sim.faults import FaultPlan

    config = carconfig.load(args.config, carconfig.parse_set(args.set))
    faults = FaultPlan.parse(args.fault, args.seed)
    return SimEngine(config, track, seed=args.seed, lidar=not args.no_lidar, faults=faults)


def build_stack_loop(args: argparse.Namespace, track: Track, mission: str):
    """The stack drives: the product's planner and control, on the services' own perception."""
    from services.runtime import carconfig
    from services.sim.closed_loop import StackLoop
    from services.sim.faults import FaultPlan

    config = carconfig.load(args.config, carconfig.parse_set(args.set))
    return StackLoop(config, track, mission, track.laps, seed=args.seed, faults=FaultPlan.parse(args.fault, args.seed))


def cmd_sim(args: argparse.Namespace) -> int:
    from services.recorder.mcap_io import McapSink
    from services.sim.engine import to_records

    track = load_track(args.track, args.laps)
    args.driver, mission = resolve_driver(args.driver, args.mission, args.no_lidar, track)
    loop = build_stack_loop(args, track, mission) if mission is not None else None
    engine = loop.engine if loop is not None else build_engine(args, track)
    counts: Counter[str] = Counter()
    t0 = time.monotonic()
    next_report = t0 + 1.0
    meta = {"track": args.track, "laps": len(engine.scenario.line.lap_s),
            "seed": args.seed, "lidar": engine.lidar_enabled, "faults": ";".join(args.fault),
            "driver": args.driver, "mission": loop.mission if loop is not None else engine.track.discipline}
    last_t = engine.epoch_ns
    with McapSink(args.output, compression=args.compression, metadata=meta) as sink:
        for rec in (loop.records() if loop is not None else to_records(engine)):
            sink.write(rec)
            counts[rec.key] += 1
            last_t = max(last_t, rec.log_time)
            now = time.monotonic()
            if now >= next_report and not args.quiet:
                sim_s = (last_t - engine.epoch_ns) / 1e9
                print(f"\rsim {sim_s:7.1f} s  lap {engine.scenario.line.laps_done(engine.scenario.driver.s)}  "
                      f"{sum(counts.values()):>9} records  {sim_s / (now - t0):5.1f}x real time",
                      end="", file=sys.stderr, flush=True)
                next_report = now + 1.0
    wall = time.monotonic() - t0
    sim_s = (last_t - engine.epoch_ns) / 1e9
    if not args.quiet:
        print(file=sys.stderr)
    print(json.dumps({"output": args.output, "sim_s": round(sim_s, 3), "wall_s": round(wall, 3),
                      "realtime_factor": round(sim_s / wall, 2) if wall else None, "records": sum(counts.values()),
                      "done": bool(engine.scenario.done),
                      "off_course": bool(engine.scenario.off_course), "faults": engine.faults.counts,
                      "keys": dict(sorted(counts.items())),
                      **({"mission": loop.result().summary()} if loop is not None else {})}))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim")
    add_scenario_args(p)
    p.add_argument("-o", "--output", required=True, help="MCAP file to write")
    p.add_argument("--compression", default="zstd", choices=["none", "lz4", "zstd"])
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--driver", choices=DRIVERS,
                   help=DRIVER_HELP + "; the stack runs in-process, faster than real time, its services' outputs "
                        "recorded too and the mission's figures printed")
    p.add_argument("--mission", choices=["acceleration", "skidpad", "autocross", "trackdrive"],
                   help="the stack's mission (default: the track's discipline)")
    p.set_defaults(func=cmd_sim)
