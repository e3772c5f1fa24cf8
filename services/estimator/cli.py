"""`fsd eval run.mcap [--json report.json] [--plots DIR]`: the estimator against truth, with baselines."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cmd_eval(args: argparse.Namespace) -> int:
    from services.estimator.eval import EvalError, evaluate, format_table, public
    from services.estimator.service import build_core
    from services.recorder.mcap_io import read_records
    from services.runtime import carconfig

    path = Path(args.recording)
    if not path.exists():
        raise FileNotFoundError(f"no such recording: {path}")
    core = build_core(carconfig.load(args.config))
    try:
        report = evaluate(read_records(path), core=core, settle_s=args.settle, smoother=not args.no_smoother,
                          keep_series=bool(args.plots))
    except EvalError as e:
        print(f"fsd eval: {e}", file=sys.stderr)
        return 2
    print(format_table(report))
    if args.json:
        Path(args.json).write_text(json.dumps(public(report), indent=2))
        print(f"report: {args.json}")
    if args.plots:
        from services.estimator.eval_plots import write_plots

        for p in write_plots(report, args.plots):
            print(f"plot: {p}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="estimator figures against the simulator's truth, with baselines")
    p.add_argument("recording", help="an MCAP recording with truth (fsd run / fsd sim)")
    p.add_argument("--json", help="write the report as JSON here")
    p.add_argument("--plots", help="write trajectory.png and errors.png into this folder")
    p.add_argument("--config", help="car config TOML (geometry and noise of the estimator run)")
    p.add_argument("--settle", type=float, default=2.0, help="seconds after initialisation not scored")
    p.add_argument("--no-smoother", action="store_true", help="skip the RTS smoother baseline (faster)")
    p.set_defaults(func=cmd_eval)
