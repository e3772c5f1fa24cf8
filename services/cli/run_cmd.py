"""`fsd run`: the main job. Router, simulated car, every service that exists and the recorder, supervised.

Writes runs/<timestamp>/run.mcap (and each process's log under runs/<timestamp>/logs/), prints progress and
ends with a summary of the recording.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from services import registry
from services.recorder import mcap_io

PY = sys.executable


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cmd_run(args: argparse.Namespace) -> int:
    from services.runtime.supervisor import Supervisor

    run_dir = Path(args.out_dir) / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=True)
    mcap_path = run_dir / "run.mcap"
    endpoint = args.connect or f"tcp/127.0.0.1:{_free_port()}"
    services = [s for s in registry.DEFAULT_UP if s in registry.BUILDERS]
    print(f"fsd run: router {endpoint}, services {', '.join(services)}, recording to {mcap_path}", flush=True)
    print("fsd run: NOTE the simulator has not landed yet: this runs the supervisor with the services that "
          f"exist ({', '.join(services)}) and the recorder for {args.duration:.0f} s.", flush=True)
    recorder = ("recorder", [PY, "-m", "services.cli.main", "record", "-o", str(mcap_path), "--connect", endpoint])
    sup = Supervisor(services, endpoint=endpoint, config_path=args.config, log_dir=run_dir / "logs",
                     status_file=run_dir / "status.json", extra=[recorder])
    sup.run(show_table=True, duration_s=args.duration, table_period_s=2.0)
    stats = mcap_io.summary(mcap_path) if mcap_path.exists() else {}
    summary = {
        "run_dir": str(run_dir),
        "recording": str(mcap_path),
        "keys": {k: {"count": v["count"], "rate_hz": round(v["rate_hz"], 2), "seq_gaps": v["seq_gaps"]}
                 for k, v in sorted(stats.items())},
        "restarts": {c.name: c.restarts for c in sup.children},
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the main job: simulated car + every service + recording + report")
    p.add_argument("--duration", type=float, default=10.0, help="seconds to run")
    p.add_argument("--out-dir", default="runs", help="parent folder of the run folder")
    p.add_argument("--connect", help="router endpoint (default: a free loopback port)")
    p.add_argument("--config", help="car config TOML")
    p.set_defaults(func=cmd_run)
