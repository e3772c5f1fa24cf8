"""`fsd run`: the main job. Router, the live simulated car, every service and the recorder, supervised.

Writes runs/<timestamp>/run.mcap (plus logs/, status.json, summary.json, report.json), shows progress (lap,
time, message rates) and ends with a summary and the estimator's evaluation report against the truth.
The run's ports and device paths are chosen per run and handed to the children through
$FSD_CONFIG_OVERRIDES, so two runs never collide.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from pathlib import Path

from services import registry
from services.recorder import mcap_io
from services.runtime.loopback import free_port
from services.sim.cli import add_scenario_args

PY = sys.executable
# Services started by `fsd run` besides the simulator, in start order (those that exist).
PIPELINE = ("gateway", "ins", "lidar", "estimator", "slam")
LINGER_S = 1.5  # after the car stops: let the last messages flow through the pipeline into the recording


def _progress(sup) -> str | None:
    sim = next((c for c in sup.children if c.name == "sim"), None)
    if sim is None or sim.health is None:
        return "waiting for the simulator ..."
    d = sim.health.details
    rates = {c.name: round(sum(c.health.out_rates.values())) for c in sup.children if c.health}
    lag = d.get("lag_ms", 0.0)
    warn = f"  (simulator {lag:.0f} ms behind real time: machine overloaded)" if lag > 50 else ""
    return (f"lap {int(d.get('lap', 0))}  sim time {d.get('sim_s', 0.0):6.1f} s{warn}  "
            f"out msg/s {' '.join(f'{k}={v}' for k, v in rates.items())}")


def cmd_run(args: argparse.Namespace) -> int:
    from services.runtime.supervisor import Supervisor

    run_dir = Path(args.out_dir) / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=True)
    mcap_path = run_dir / "run.mcap"
    endpoint = args.connect or f"tcp/127.0.0.1:{free_port()}"
    overrides = {
        "interfaces.canhub.port": free_port(),
        "interfaces.vn300.kind": "serial",
        "interfaces.vn300.port": str((run_dir / "vn300.pty").resolve()),
        "interfaces.ouster.lidar_port": free_port(socket.SOCK_DGRAM),
        "interfaces.ouster.imu_port": free_port(socket.SOCK_DGRAM),
        "sim.track": args.track,
        "sim.laps": args.laps or 0,
        "sim.seed": args.seed,
        "sim.lidar": not args.no_lidar,
        "sim.faults": args.fault,
        "sim.speed": args.speed,
        # the simulated Ouster's clock is known exactly (like a PTP-synced sensor): the lidar maps its stamps
        # with it, so a simulator that falls behind real time on a loaded machine does not skew them
        "services.lidar.clock.mode": "fixed",
        # likewise the DCU's receive clock for CAN (services/sim/live.py): the gateway's PPS sync stays valid
        "sim.can_stamps": "simulated",
        # the simulator, every service and the recorder share this machine's cores: when it cannot keep real
        # time the CAN and VN-300 paths fall behind by different amounts (100+ ms apart on 2 cores); the
        # estimator holds its output that long so each state includes all measurements up to its stamp
        "services.estimator.output_delay_s": 0.3,
    }
    services = [s for s in PIPELINE if s in registry.BUILDERS]
    print(f"fsd run: {args.track}, router {endpoint}, services sim + {', '.join(services)}, recording to {mcap_path}",
          flush=True)
    recorder = ("recorder", [PY, "-m", "services.cli.main", "record", "-o", str(mcap_path), "--connect", endpoint])
    sim = ("sim", [PY, "-m", "services.cli.main", "service", "sim"])
    sup = Supervisor(services, endpoint=endpoint, config_path=args.config, log_dir=run_dir / "logs",
                     status_file=run_dir / "status.json", extra=[recorder], oneshot=[sim],
                     env={"FSD_CONFIG_OVERRIDES": json.dumps(overrides)})
    # the recorder first, so that nothing the simulator sends is missed
    sup.children.sort(key=lambda c: {"router": 0, "recorder": 1, "sim": 9}.get(c.name, 5))
    t0 = time.monotonic()
    sup.run(show_table=True, duration_s=args.duration, table_period_s=2.0, status_hook=_progress,
            linger_s=LINGER_S)
    wall = time.monotonic() - t0
    stats = mcap_io.summary(mcap_path) if mcap_path.exists() else {}
    sim_child = next(c for c in sup.children if c.name == "sim")
    summary = {
        "run_dir": str(run_dir),
        "recording": str(mcap_path),
        "track": args.track,
        "finished": sim_child.finished,
        "wall_s": round(wall, 1),
        "keys": {k: {"count": v["count"], "rate_hz": round(v["rate_hz"], 2), "seq_gaps": v["seq_gaps"]}
                 for k, v in sorted(stats.items())},
        "restarts": {c.name: c.restarts for c in sup.children},
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    report = _report(mcap_path, run_dir, args.config)
    if report is not None:
        print(report)
    return 0 if sim_child.finished or args.duration else 1


def _report(mcap_path: Path, run_dir: Path, config_path: str | None) -> str | None:
    """The whole stack (estimator + baselines, lidar, slam) against the truth, as tables; JSON in report.json."""
    from services.pipeline.report import EvalError, format_report, full_report, public
    from services.runtime import carconfig

    if not mcap_path.exists():
        return None
    try:
        report = full_report(mcap_io.read_records(mcap_path), carconfig.load(config_path))
    except EvalError as e:
        return f"no evaluation: {e}"
    (run_dir / "report.json").write_text(json.dumps(public(report), indent=2))
    return format_report(report)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the main job: simulated car + every service + recording + report")
    add_scenario_args(p, default_track="autocross")
    p.add_argument("--speed", type=float, default=1.0, help="real-time factor of the simulator")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: when the car is done)")
    p.add_argument("--out-dir", default="runs", help="parent folder of the run folder")
    p.add_argument("--connect", help="router endpoint (default: a free loopback port)")
    p.set_defaults(func=cmd_run)
