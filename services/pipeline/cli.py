"""`fsd eval run.mcap [--json report.json] [--plots DIR] [--config car.toml]`: the whole stack against truth.

The recording is completed offline first (the drivers, estimator, lidar and SLAM cores it lacks run over it),
then scored: estimator and baselines, LiDAR cones, SLAM map and pose (services.pipeline.report).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cmd_eval(args: argparse.Namespace) -> int:
    from services.pipeline.report import EvalError, format_report, full_report, public
    from services.recorder.mcap_io import read_records
    from services.runtime import carconfig

    path = Path(args.recording)
    if not path.exists():
        raise FileNotFoundError(f"no such recording: {path}")
    config = carconfig.load(args.config)
    progress = None if args.quiet else (lambda line: print(f"fsd eval: {line}", file=sys.stderr, flush=True))
    try:
        report = full_report(read_records(path), config, plots_dir=args.plots, settle_s=args.settle,
                             smoother=not args.no_smoother, progress=progress)
    except EvalError as e:
        print(f"fsd eval: {e}", file=sys.stderr)
        return 2
    print(format_report(report))
    if args.json:
        Path(args.json).write_text(json.dumps(public(report), indent=2))
        print(f"report: {args.json}")
    for p in report.get("plots", []):
        print(f"plot: {p}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="the whole stack (drivers run offline where missing) against the truth")
    p.add_argument("recording", help="an MCAP recording with truth (fsd run / fsd sim)")
    p.add_argument("--json", help="write the report as JSON here")
    p.add_argument("--plots", help="write trajectory.png and errors.png into this folder")
    p.add_argument("--config", help="car config TOML (the cores run offline and the geometry)")
    p.add_argument("--settle", type=float, default=2.0, help="seconds after initialisation not scored")
    p.add_argument("--no-smoother", action="store_true", help="skip the RTS smoother baseline (faster)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_eval)
