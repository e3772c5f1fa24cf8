"""`fsd eval run.mcap [--rerun] [--json report.json] [--plots DIR] [--config car.toml]`: the whole stack against
truth.

The recording is completed offline first (the drivers, estimator, lidar and SLAM cores it lacks run over it),
then scored: estimator and baselines, LiDAR cones, SLAM map and pose (services.pipeline.report), and the mission
beside the truth driver's run of the same track (services.pipeline.mission; the track from the MCAP metadata).

--rerun: the recording scored as recorded (live: what the services published) beside the same recording
re-processed offline from its raw keys only, live vs offline per figure, and the services that failed
(services.pipeline.compare); exit 1 when one did. `fsd run` reports this way.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cmd_eval(args: argparse.Namespace) -> int:
    from services.recorder.mcap_io import read_metadata, read_records

    records = read_records(args.recording)  # a bad file: RecordingError (one line, exit 2) before the imports
    metadata = read_metadata(args.recording)
    from services.pipeline.compare import format_rerun, rerun_report
    from services.pipeline.report import EvalError, format_report, full_report, public
    from services.runtime import carconfig

    config = carconfig.load(args.config)
    progress = None if args.quiet else (lambda line: print(f"fsd eval: {line}", file=sys.stderr, flush=True))
    run = rerun_report if args.rerun else full_report
    try:
        report = run(records, config, plots_dir=args.plots, settle_s=args.settle,
                     smoother=not args.no_smoother, progress=progress, metadata=metadata)
    except EvalError as e:
        print(f"fsd eval: {e}", file=sys.stderr)
        return 2
    print(format_rerun(report) if args.rerun else format_report(report))
    if args.json:
        Path(args.json).write_text(json.dumps(public(report), indent=2))
        print(f"report: {args.json}")
    for p in (report["live"] if args.rerun else report).get("plots", []):
        print(f"plot: {p}")
    return 1 if args.rerun and report["failures"] else 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="the whole stack (drivers run offline where missing) against the truth")
    p.add_argument("recording", help="an MCAP recording with truth (fsd run / fsd sim)")
    p.add_argument("--rerun", action="store_true",
                   help="score the recording as recorded (live) beside the same recording re-processed from its raw "
                        "keys (fsd/raw/** + truth): live vs offline per figure, the services that failed (exit 1)")
    p.add_argument("--json", help="write the report as JSON here")
    p.add_argument("--plots", help="write trajectory.png, errors.png and mission.png into this folder (--rerun: "
                                   "of the live estimate)")
    p.add_argument("--config", help="car config TOML (the cores run offline and the geometry)")
    p.add_argument("--settle", type=float, default=2.0, help="seconds after initialisation not scored")
    p.add_argument("--no-smoother", action="store_true", help="skip the RTS smoother baseline (faster)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_eval)
