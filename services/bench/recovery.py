"""Recovery after a crash: a live `fsd run`, one service SIGKILLed at a time, each one's time back to output.

    python -m services.bench.recovery --track acceleration --kill lidar ins estimator gateway slam --every 1.3

Starts `fsd run` on a free loopback port and watches it through its router (this process subscribes to every
service's output keys, the health and fsd/clock; arrival times on this process's monotonic clock). Once the
estimator publishes, it kills the named services (the pids the supervisor writes to status.json) on the simulator's
clock: the first `--first` simulated seconds into the run, then one every `--every` simulated seconds (simulated,
not wall: on a slow machine the sequence still falls inside the track), and after the run prints per kill: kill ->
restart (the new process's start time, from /proc), restart -> node up (the health's uptime), node up -> first
output, and from the kill to the first output (wall and simulated seconds, the latter from fsd/clock) and to every
output key being back ("all keys", those with a period under 1 s before the kill). Then the run's report: the
outage windows it names, the figures. The chaos test (tests/integration/test_chaos.py) runs the same sequence and
asserts on this result.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from schemas import SchemaError, decode, keys
from schemas.enums import StateFlags
from services.pipeline.offline import STAGES
from services.runtime import zsession
from services.runtime.loopback import free_port

ROOT = Path(__file__).resolve().parents[2]
OUTPUTS: dict[str, tuple[keys.Stream, ...]] = {st.service: st.outputs for st in STAGES}
# the default sequence: the gateway after its clock sync (~3 s simulated: clock_min_samples PPS pulses), so that
# its restart shows the stored fit; SLAM's last kill leaves it ~2 s of the acceleration track's ~8.4 s to settle
KILLS = ("lidar", "ins", "estimator", "gateway", "slam")
FIRST_S = 1.0
EVERY_S = 1.3
SLOW_PERIOD_S = 1.0  # keys slower than this before the kill (maps, the ENU reference) are not waited for
_CLK_TCK = os.sysconf("SC_CLK_TCK")


def _start_time_mono(pid: int) -> float | None:
    """The process's start on CLOCK_MONOTONIC (from /proc/PID/stat; 10 ms resolution), None when gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    since_boot = int(fields[19]) / _CLK_TCK
    return time.monotonic() - (time.clock_gettime(time.CLOCK_BOOTTIME) - since_boot)


@dataclass
class Observer:
    """Arrival times (monotonic s) per key, fsd/clock (monotonic s, simulated s), health (s, service, pid, uptime)."""

    arrivals: dict[str, list[float]] = field(default_factory=dict)
    clock: list[tuple[float, float]] = field(default_factory=list)
    health: list[tuple[float, str, int, float]] = field(default_factory=list)

    def on_output(self, sample: zenoh.Sample) -> None:
        self.arrivals.setdefault(str(sample.key_expr), []).append(time.monotonic())

    def on_state(self, sample: zenoh.Sample) -> None:
        """fsd/state counts once initialised (before, the estimator publishes placeholders)."""
        t = time.monotonic()
        try:
            flags = decode(keys.STATE.key(), sample.payload.to_bytes()).flags
        except SchemaError:
            return
        if not flags & StateFlags.NOT_INITIALISED:
            self.arrivals.setdefault(keys.STATE.key(), []).append(t)

    def on_clock(self, sample: zenoh.Sample) -> None:
        t = time.monotonic()
        try:
            self.clock.append((t, decode(keys.CLOCK.key(), sample.payload.to_bytes()).header.stamp / 1e9))
        except SchemaError:
            pass

    def on_health(self, sample: zenoh.Sample) -> None:
        t = time.monotonic()
        try:
            h = decode(str(sample.key_expr), sample.payload.to_bytes())
        except SchemaError:
            return
        self.health.append((t, h.service, h.pid, h.uptime_s))

    def sim_s(self, t: float | np.ndarray) -> float | np.ndarray:
        """Simulated time [s] since the first fsd/clock at monotonic instant(s) t (interpolated on fsd/clock)."""
        c = np.asarray(self.clock[:])
        v = np.interp(t, c[:, 0], c[:, 1] - c[0, 1])
        return float(v) if np.ndim(v) == 0 else v

    def sim_now(self) -> float | None:
        """The newest fsd/clock [s since the first], None before one arrived."""
        return self.clock[-1][1] - self.clock[0][1] if self.clock else None

    def service_keys(self, service: str) -> list[str]:
        return sorted(k for k in list(self.arrivals) if any(s.matches(k) for s in OUTPUTS.get(service, ())))


@dataclass
class Kill:
    service: str
    t_kill: float  # monotonic s
    pid: int
    t_spawn: float | None = None  # the restarted process's start (monotonic s; a warm spare's is before the kill)
    t_seen: float | None = None  # when status.json first showed the new pid
    new_pid: int | None = None

    @property
    def t_restart(self) -> float | None:
        """When the service restarted: its new process's start, or a warm spare's takeover (status.json)."""
        if self.t_spawn is not None and self.t_spawn > self.t_kill:
            return self.t_spawn
        return self.t_seen


def _status(run_dir: Path) -> dict[str, dict]:
    try:
        return {r["service"]: r for r in json.loads((run_dir / "status.json").read_text())["services"]}
    except (OSError, ValueError, KeyError):
        return {}


def run_chaos(track: str, kill: list[str], every_s: float, first_s: float, out_dir: Path, seed: int = 0,
              timeout_s: float = 400.0, log: Path | None = None) -> dict:
    """One `fsd run` with the kill sequence (module doc); the measured result (see `results`)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out_dir.mkdir(parents=True, exist_ok=True)
    # the truth driver: the kills measure the pipeline's recovery; with the stack driving, a killed estimator
    # is an emergency stop by design (tests/sim/test_closed_loop_faults.py)
    cmd = [sys.executable, "-m", "services.cli.main", "run", "--track", track, "--driver", "truth", "--seed",
           str(seed), "--out-dir", str(out_dir), "--connect", endpoint]
    log = log or out_dir / "fsd_run.log"
    obs = Observer()
    kills: list[Kill] = []
    t0 = time.monotonic()
    with open(log, "w") as logf:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=logf, stderr=subprocess.STDOUT, start_new_session=True,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
    session = None
    try:
        session = zsession.open_client(endpoint)
        for svc in OUTPUTS:
            for s in OUTPUTS[svc]:
                session.declare_subscriber(s.pattern, obs.on_state if s is keys.STATE else obs.on_output)
        session.declare_subscriber(keys.CLOCK.key(), obs.on_clock)
        session.declare_subscriber(keys.HEALTH.pattern, obs.on_health)
        run_dir = None
        state_key = keys.STATE.key()
        schedule: list[tuple[float, str]] | None = None
        while proc.poll() is None:
            if time.monotonic() - t0 > timeout_s:
                raise TimeoutError(f"fsd run did not end within {timeout_s:.0f} s (log: {log})")
            time.sleep(0.02)
            if run_dir is None:
                dirs = sorted(p for p in out_dir.iterdir() if p.is_dir())
                run_dir = dirs[-1] if dirs else None
                continue
            now = obs.sim_now()
            if schedule is None and obs.arrivals.get(state_key) and now is not None:
                schedule = [(first_s + i * every_s, svc) for i, svc in enumerate(kill)]
            status = _status(run_dir)
            for k in kills:  # the restarted process: its start time while it is alive
                if k.new_pid is None:
                    pid = status.get(k.service, {}).get("pid")
                    if pid and pid != k.pid:
                        k.new_pid, k.t_spawn, k.t_seen = pid, _start_time_mono(pid), time.monotonic()
            while schedule and now is not None and now >= schedule[0][0]:
                _, svc = schedule.pop(0)
                pid = status.get(svc, {}).get("pid")
                if not pid:
                    continue
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    continue
                kills.append(Kill(svc, time.monotonic(), pid))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        if session is not None:
            session.close()
    assert run_dir is not None
    report_path = run_dir / "report.json"
    return {"track": track, "rc": proc.returncode, "wall_s": round(time.monotonic() - t0, 1),
            "run_dir": str(run_dir), "log": str(log), "kills": results(obs, kills),
            "report": json.loads(report_path.read_text()) if report_path.exists() else None,
            "summary": json.loads((run_dir / "summary.json").read_text())
            if (run_dir / "summary.json").exists() else None}


def results(obs: Observer, kills: list[Kill]) -> list[dict]:
    """Per kill: the phases of the restart (wall s) and the time back to output (wall and simulated s)."""
    out = []
    for k in kills:
        row: dict = {"service": k.service, "kill_sim_s": round(obs.sim_s(k.t_kill), 3),
                     "warm_spare": k.t_spawn is not None and k.t_spawn < k.t_kill}
        t_restart = k.t_restart
        if t_restart is not None:
            row["kill_to_spawn_s"] = round(t_restart - k.t_kill, 2)
        up = next(((t, up) for t, svc, pid, up in obs.health if svc == k.service and pid == k.new_pid), None)
        t_node = up[0] - up[1] if up else None
        if t_node is not None and t_restart is not None:
            row["spawn_to_node_s"] = round(t_node - t_restart, 2)
        per_key: dict[str, dict] = {}
        firsts = []
        for key in obs.service_keys(k.service):
            arr = np.asarray(obs.arrivals[key])
            before, after = arr[arr < k.t_kill], arr[arr > k.t_kill]
            if len(before) < 3:
                continue
            period = float(np.median(np.diff(obs.sim_s(before[-50:]))))
            # the first arrivals after the kill may still be the dead process's (in flight): only what came after
            # the restart counts (when the restart was seen); nothing after it: the service is not back
            new = after[after > (t_restart or k.t_kill)]
            if not len(new):
                per_key[key] = {"back_wall_s": None, "back_sim_s": None, "slow": period > SLOW_PERIOD_S}
                continue
            first = new[0]
            firsts.append(first)
            per_key[key] = {"back_wall_s": round(first - k.t_kill, 2),
                            "back_sim_s": round(obs.sim_s(first) - obs.sim_s(k.t_kill), 3),
                            "outage_sim_s": round(obs.sim_s(first) - obs.sim_s(before[-1]), 3),
                            "slow": period > SLOW_PERIOD_S}
        row["keys"] = per_key
        if firsts:
            f = min(firsts)
            row["first_output_wall_s"] = round(f - k.t_kill, 2)
            row["first_output_sim_s"] = round(obs.sim_s(f) - obs.sim_s(k.t_kill), 3)
            if t_node is not None:
                row["node_to_output_s"] = round(f - t_node, 2)
        fast = [v for v in per_key.values() if not v["slow"]]
        if fast and all(v["back_wall_s"] is not None for v in fast):
            row["all_back_wall_s"] = max(v["back_wall_s"] for v in fast)
            row["all_back_sim_s"] = max(v["back_sim_s"] for v in fast)
        else:
            row["all_back_wall_s"] = row["all_back_sim_s"] = None
        out.append(row)
    return out


def format_table(rows: list[dict]) -> str:
    cols = (("kill_sim_s", "killed at sim s"), ("kill_to_spawn_s", "kill->restart"), ("spawn_to_node_s", "->node up"),
            ("node_to_output_s", "->1st output"), ("first_output_wall_s", "1st out wall"),
            ("first_output_sim_s", "1st out sim"), ("all_back_wall_s", "all keys wall"),
            ("all_back_sim_s", "all keys sim"))
    head = f"{'service':<10}" + "".join(f"{label:>15}" for _, label in cols)
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['service']:<10}" + "".join(
            f"{'-' if r.get(k) is None else r[k]:>15}" for k, _ in cols))
    lines.append("(seconds; wall = this machine's, sim = the simulator's fsd/clock, from the run's first; restart: "
                 "the new process's start or a warm spare's takeover; node up: the node built and its session open "
                 "(from its health's uptime); 'all keys': every output key with a period under "
                 f"{SLOW_PERIOD_S:g} s back; '-': never back before the run ended)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.bench.recovery", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--track", default="acceleration")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kill", nargs="+", default=list(KILLS))
    ap.add_argument("--every", type=float, default=EVERY_S, help="simulated seconds between kills")
    ap.add_argument("--first", type=float, default=FIRST_S, help="simulated second of the first kill")
    ap.add_argument("--out-dir", default="runs/recovery")
    ap.add_argument("--timeout", type=float, default=600.0)
    ap.add_argument("--json", help="also write the result here")
    args = ap.parse_args(argv)
    res = run_chaos(args.track, args.kill, args.every, args.first, Path(args.out_dir), args.seed, args.timeout)
    print(format_table(res["kills"]))
    for r in res["kills"]:
        print(f"  {r['service']}: " + ", ".join(
            f"{k} {v['back_sim_s']}" for k, v in r["keys"].items()))
    rep = res["report"] or {}
    print(json.dumps({"rc": res["rc"], "wall_s": res["wall_s"], "run_dir": res["run_dir"],
                      "failures": [f["message"] for f in rep.get("failures", [])],
                      "outages": rep.get("outages"),
                      "restarts": (res["summary"] or {}).get("restarts")}, indent=1))
    comp = rep.get("comparison", {}).get("figures", {})
    for name in ("estimator.position_rmse_m", "lidar.scans", "lidar.precision", "slam.poses", "slam.pose_rmse_m"):
        if name in comp:
            print(f"  {name}: live {comp[name]['live']} offline {comp[name]['offline']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
