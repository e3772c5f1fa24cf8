"""`fsd run`: the main job. Router, the live simulated car, every service and the recorder, supervised.

Writes runs/<timestamp>/run.mcap (plus logs/, status.json, summary.json, report.json), shows progress (lap,
time, message rates) and ends with a summary and the report: what the services published live against the same
recording re-processed offline from its raw keys, per figure, and the services that failed (exit 1).
The run's ports and device paths are chosen per run and handed to the children through
$FSD_CONFIG_OVERRIDES, so two runs never collide.

The stack drives (`--driver stack`, the default; issue #16): the live closed loop. The planner and control run
too, the simulator is the car driven by the DV_* frames the gateway writes to its vehicle bus ([sim] driver =
"stack"; the gateway's command allow-list opened by closed_loop.driving_config), the mission is the track's
discipline unless --mission (whose track is the default then), and the summary says whether the mission
completed (the simulator's done flag: at rest in the stop zone after the laps). `--driver truth` (the default
with --no-lidar): the simulator's reference driver on its line, no planner or control.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from pathlib import Path

from services import registry
from services.common.errors import InputError
from services.control.as_state import MISSIONS, AsState
from services.recorder import mcap_io
from services.runtime import carconfig
from services.runtime.loopback import free_port
from services.sim.cli import DRIVER_HELP, DRIVERS, add_scenario_args, load_track, resolve_driver

PY = sys.executable
# Services started by `fsd run` besides the simulator, in pipeline order (those that exist): the supervisor stops
# them in this order, so what each flushes on its way out reaches the next one and the recording.
PIPELINE = ("gateway", "ins", "estimator", "lidar", "slam")
DRIVING = ("planner", "control")  # with --mission, stopped first: no command goes out once the gateway is gone
RECORDER_CONNECT_S = 60.0
LINGER_S = 1.5  # after the car stops: let the last messages flow through the pipeline into the recording
LAG_WARN_MS = 500.0  # --clock wall: warn whenever the simulator is this far behind real time
CLOCK_LINES = {
    "sim": "clock: simulated time (fsd/clock): every receive stamp is the simulator's time, so the simulator may "
           "fall behind real time on this machine without changing any content",
    "wall": "clock: wall (this machine's clock), as on the car: receive stamps are honest only while the "
            "simulator keeps real time (a warning shows whenever it is > 0.5 s behind)",
}


def _sim_details(sup) -> dict | None:
    sim = next((c for c in sup.children if c.name == "sim"), None)
    return None if sim is None or sim.health is None else sim.health.details


def _progress(sup) -> str | None:
    d = _sim_details(sup)
    if d is None:
        return "waiting for the simulator ..."
    rates = {c.name: round(sum(c.health.out_rates.values())) for c in sup.children if c.health}
    lag = d.get("lag_ms", 0.0)
    rtf = d.get("real_time_factor")
    if d.get("clock_sim"):
        pace = f"x{rtf:.2f} real time, " if rtf is not None else ""
        warn = f"  ({pace}{lag / 1e3:.1f} s behind: simulated-time clock, content unaffected)" if lag > 50 else ""
        unit = "msg/sim-s"
    else:
        warn = f"  (WARNING: simulator {lag:.0f} ms behind real time: receive stamps off by that)" if lag > 50 else ""
        unit = "msg/s"
    drive = f"AS {_as_name(d['dv.as_state'])}  " if "dv.as_state" in d else ""
    return (f"lap {int(d.get('lap', 0))}  {drive}sim time {d.get('sim_s', 0.0):6.1f} s{warn}  "
            f"out {unit} {' '.join(f'{k}={v}' for k, v in rates.items())}")


class _LagWarning:
    """--clock wall: a warning line (stderr) for each simulator health report more than LAG_WARN_MS behind."""

    def __init__(self) -> None:
        self._seen: object = None
        self.warnings = 0

    def __call__(self, sup) -> None:
        sim = next((c for c in sup.children if c.name == "sim"), None)
        h = sim.health if sim is not None else None
        if h is None or h is self._seen:
            return
        self._seen = h
        lag = h.details.get("lag_ms", 0.0)
        if lag > LAG_WARN_MS and not h.details.get("clock_sim"):
            self.warnings += 1
            print(f"fsd run: WARNING: the simulator is {lag / 1e3:.2f} s behind real time at sim time "
                  f"{h.details.get('sim_s', 0.0):.1f} s: with --clock wall every receive stamp (lidar clock "
                  "estimation, CAN, recorder) is off by that; use --clock sim on this machine",
                  file=sys.stderr, flush=True)


def _check_inputs(args: argparse.Namespace) -> dict:
    """Bad input fails `fsd run` here, in one line, before anything starts: the car config, the track, the
    faults, the speed. (What only a service can check, e.g. its device, stops the run once it exits 2.)
    Returns the user's --set overrides."""
    from services.sim.faults import FaultPlan

    user = carconfig.parse_set(args.set)
    carconfig.load(args.config, user)
    args.driver, args.mission = resolve_driver(args.driver, args.mission, args.no_lidar,
                                               load_track(args.track, args.laps))
    FaultPlan.parse(args.fault, args.seed)
    if not args.speed > 0:
        raise InputError(f"--speed must be > 0, got {args.speed:g}")
    return user


def _mission_overrides(args: argparse.Namespace, user: dict) -> dict:
    """--mission: the stack drives (module doc); the planner's laps are the track's."""
    from services.sim.closed_loop import driving_config

    if not args.mission:
        # the simulator, every service and the recorder share this machine's cores: when it cannot keep real
        # time the CAN and VN-300 paths fall behind by different amounts (100+ ms apart on 2 cores); the
        # estimator holds its output that long so each state includes all measurements up to its stamp
        return {"sim.driver": "truth", "services.estimator.output_delay_s": 0.3}
    # a car driving on the state needs it now: the estimator's output delay stays the car config's (0), and
    # late measurements are still applied at their time within its history
    config = driving_config(carconfig.load(args.config, user))
    return {"sim.driver": "stack", "services.planner.mission": args.mission,
            "services.planner.laps": load_track(args.track, args.laps).laps, "services.control.mission": args.mission,
            "services.gateway.command_allow_list": config.get("services.gateway.command_allow_list", (list, dict))}


def _sim_result(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def cmd_run(args: argparse.Namespace) -> int:
    from services.runtime.supervisor import INPUT_ERROR_EXIT, Supervisor

    args.track = args.track or args.mission or "autocross"
    user = _check_inputs(args)
    run_dir = Path(args.out_dir) / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=True)
    mcap_path = run_dir / "run.mcap"
    endpoint = args.connect or f"tcp/127.0.0.1:{free_port()}"
    overrides = {
        **user,  # the user's --set first: the run's own ports and paths win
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
        # every process's receive stamps (services/runtime/clock.py): "sim" follows the simulator's fsd/clock,
        # so the lidar's own clock estimation ("receive") runs on honest stamps however far the simulator lags
        "runtime.clock": args.clock,
        # ... and on this machine also from a shared file the simulator writes ahead of each instant's data
        # (over Zenoh alone an overloaded router lets the sensors' UDP packets overtake the clock)
        "runtime.clock_file": str((run_dir / "sim.clock").resolve()) if args.clock == "sim" else "",
        # CAN: in simulated time the simulated DCU's receive clock stamps the frames (its clock model, the
        # equivalent for CAN); with the wall clock the gateway's receivers stamp them on receipt, as on the car
        "sim.can_stamps": "simulated" if args.clock == "sim" else "receive",
        # the driver (and the estimator's output delay: _mission_overrides)
        **_mission_overrides(args, user),
        "sim.result_file": str((run_dir / "sim_result.json").resolve()),
        # a restarted gateway continues from its last clock fit instead of waiting for new PPS pulses
        "services.gateway.clock_state_file": str((run_dir / "gateway_clock.json").resolve()),
    }
    services = [s for s in (DRIVING if args.mission else ()) + PIPELINE if s in registry.BUILDERS]
    driver = f"mission {args.mission}, driven by the stack" if args.mission else "truth driver"
    print(f"fsd run: {args.track} ({driver}), router {endpoint}, services sim + {', '.join(services)}, "
          f"recording to {mcap_path}", flush=True)
    print(f"fsd run: {CLOCK_LINES[args.clock]}", flush=True)
    # the recorder starts with the router, which may not listen yet: it waits up to a minute, not a verb's 3 s
    recorder = ("recorder", [PY, "-m", "services.cli.main", "record", "-o", str(mcap_path), "--connect", endpoint,
                             "--connect-timeout", str(RECORDER_CONNECT_S),
                             "--clock", args.clock, "--clock-file", overrides["runtime.clock_file"],
                             *_meta_args(args)])
    sim = ("sim", [PY, "-m", "services.cli.main", "service", "sim"])
    sup = Supervisor(services, endpoint=endpoint, config_path=args.config, log_dir=run_dir / "logs",
                     status_file=run_dir / "status.json", extra=[recorder], oneshot=[sim],
                     env={"FSD_CONFIG_OVERRIDES": json.dumps(overrides)}, hold_oneshot=True, fail_fast=True)
    # the recorder first, so that nothing the simulator sends is missed; the simulator once every service and
    # the recorder report health (hold_oneshot): none misses the start of the run while importing its libraries
    sup.children.sort(key=lambda c: {"router": 0, "recorder": 1, "sim": 9}.get(c.name, 5))
    t0 = time.monotonic()
    sup.run(show_table=True, duration_s=args.duration, table_period_s=2.0, status_hook=_progress,
            linger_s=LINGER_S, poll_hook=_LagWarning() if args.clock == "wall" else None)
    wall = time.monotonic() - t0
    stats = mcap_io.summary(mcap_path) if mcap_path.exists() else {}
    sim_child = next(c for c in sup.children if c.name == "sim")
    result = _sim_result(run_dir / "sim_result.json")
    summary = {
        "run_dir": str(run_dir),
        "recording": str(mcap_path),
        "track": args.track,
        "mission": args.mission or "",
        "driver": args.driver,
        "finished": sim_child.finished,
        "completed": bool(result.get("done")),  # the simulator's done flag: at rest in the stop zone, laps done
        "sim": result,
        "wall_s": round(wall, 1),
        "keys": {k: {"count": v["count"], "rate_hz": round(v["rate_hz"], 2), "seq_gaps": v["seq_gaps"]}
                 for k, v in sorted(stats.items())},
        "restarts": {c.name: c.restarts for c in sup.children},
        # the children's config on top of the file: the report re-processes the recording with it (to repeat
        # that: FSD_CONFIG_OVERRIDES="$(jq -c .config_overrides summary.json)" fsd eval --rerun run.mcap)
        "config_overrides": overrides,
    }
    if sup.failure is not None:
        summary["failure"] = sup.failure
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    if args.mission:
        print(f"fsd run: mission {args.mission} {'COMPLETED' if summary['completed'] else 'NOT completed'} "
              f"({result.get('ended', 'no result')}; {result.get('sim_s', 0.0):.1f} s simulated, "
              f"{result.get('dv.frames', 0)} DV frames received, AS {_as_name(result.get('dv.as_state'))}, "
              f"{result.get('dv.timeouts', 0)} command timeouts)", flush=True)
    if sup.failure is not None:  # a child's bad input, or the simulator died: no report of a broken run
        why = f"run stopped: {sup.failure} (logs in {run_dir / 'logs'})"
        if sup.failure_exit == INPUT_ERROR_EXIT:
            raise InputError(why)
        print(f"fsd run: {why}", file=sys.stderr, flush=True)
        return 1
    report, failed = _report(mcap_path, run_dir, args.config, overrides) if not args.no_report else (None, False)
    if report is not None:
        print(report)
    completed = summary["completed"] or not args.mission
    return 0 if (sim_child.finished or args.duration) and completed and not failed else 1


def _as_name(state: object) -> str:
    try:
        return AsState(int(state)).name  # type: ignore[call-overload]
    except (TypeError, ValueError):
        return "-"


def _meta_args(args: argparse.Namespace) -> list[str]:
    """The recording's metadata (as `fsd sim` writes it, plus the mission and the driver)."""
    meta = {"track": args.track, "laps": load_track(args.track, args.laps).laps, "seed": args.seed,
            "lidar": not args.no_lidar, "faults": ";".join(args.fault), "mission": args.mission or "",
            "driver": args.driver}
    return [a for k, v in meta.items() for a in ("--meta", f"{k}={v}")]


def _report(mcap_path: Path, run_dir: Path, config_path: str | None, overrides: dict) -> tuple[str | None, bool]:
    """(text, a service failed): what the services published live against the same recording re-processed
    offline from its raw keys with the run's config (services.pipeline.compare); JSON in report.json."""
    from services.pipeline.compare import format_rerun, rerun_report
    from services.pipeline.report import EvalError, public

    if not mcap_path.exists():
        return None, False
    print("fsd run: scoring the recording as recorded, and re-processing it offline from its raw keys ...",
          flush=True)
    try:
        report = rerun_report(mcap_io.read_records(mcap_path), carconfig.load(config_path, overrides),
                              progress=lambda line: print(f"fsd run: offline {line}", flush=True),
                              metadata=mcap_io.read_metadata(mcap_path))  # the mission section (track, laps, driver)
    except EvalError as e:
        return f"no evaluation: {e}", True
    (run_dir / "report.json").write_text(json.dumps(public(report), indent=2))
    return format_rerun(report), bool(report["failures"])


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run")
    add_scenario_args(p, default_track="the mission's, else autocross")
    p.set_defaults(track=None)  # --mission M: the mission's track, else autocross
    p.add_argument("--driver", choices=DRIVERS,
                   help=DRIVER_HELP + "; the stack drives the simulated car live through the CAN command path")
    p.add_argument("--mission", choices=MISSIONS,
                   help="the stack's mission, on the mission's track unless --track (default: the track's "
                        "discipline; with --driver truth it only picks the track)")
    p.add_argument("--speed", type=float, default=1.0, help="real-time factor of the simulator")
    p.add_argument("--clock", choices=("sim", "wall"), default="sim",
                   help="receive stamps from the simulator's time (sim, default: honest however far it lags) or "
                        "this machine's clock (wall: as on the car, honest only while the simulator keeps real time)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: when the car is done)")
    p.add_argument("--out-dir", default="runs", help="parent folder of the run folder")
    p.add_argument("--no-report", action="store_true",
                   help="no report: skip re-processing the recording offline (the summary and the recording only)")
    p.add_argument("--connect", help="router endpoint (default: a free loopback port)")
    p.set_defaults(func=cmd_run)
