"""`fsd bench stack`: the whole stack at the car's data rate, from a recording, with CPU, latency and errors.

    fsd bench stack [--recording R | --track T --seed S] [--speed 1 2 4] [--seconds S] [--json OUT]

A recording made by `fsd sim` (so its timing is the car's; made once into --work-dir unless --recording names
one) has its raw keys (`fsd/raw/**`: CAN, VN-300, Ouster packets and metadata) republished by `fsd replay`'s
code (services/recorder/replay.py) at each --speed through a Zenoh router on a free loopback port into every
service (gateway, ins, lidar, estimator, slam) under the supervisor (services/runtime/supervisor.py, no warm
spares), with the recorder (`fsd record`), all on the car config (`--set` for overrides) with the devices replaced
by nothing (CAN on python-can's in-process virtual bus, the VN-300 on an idle UDP port, the lidar without UDP).
The replay starts once every process reported health; it ends, and the stack is given until every process has
taken all its input (two health reports in a row with the same count received; at most DRAIN_MAX_S): the
backlog is that time, from the replay's end to the last state, cones or pose that arrived.

Per speed it reports: CPU per process and in all, in % of one core (utime + stime from /proc/PID/stat over the
replay's wall time: while the data flowed, `cpu_pct`, and up to the end of the drain, `cpu_pct_with_backlog`,
the work the data caused when the stack fell behind); messages in and out per service and the
recorder's (their last health); every error count (rejections by reason, undecodable, handler errors, invalid
outputs) and drops (node queue full, seq gaps at each service's inputs and at the recorder, raw records not
recorded); end-to-end latency from the recording (the recorder's receive times, one clock): raw -> state: for the
state at tick T, from the arrival of the first raw CAN or VN-300 packet the car received after T (no measurement
later than T can come earlier: a bound on the state's trigger, so it includes up to one packet interval of
waiting for data) to the state's arrival; raw -> cones (and -> SLAM pose): from the arrival of the raw lidar
packet that carries the scan's newest column (the first one received at or after the scan's stamp) to the cones'
(the pose's) arrival. `keeps_up`: no drops, no errors, no restart and a backlog under KEEP_UP_BACKLOG_S.
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from schemas import SchemaError, decode, keys
from schemas.enums import StateFlags
from services.common.record import Record
from services.recorder import mcap_io
from services.recorder.replay import replay
from services.runtime import carconfig, zsession
from services.runtime.loopback import free_port
from services.runtime.supervisor import Supervisor

PY = sys.executable
ROOT = Path(__file__).resolve().parents[2]
SERVICES = ("gateway", "ins", "estimator", "lidar", "slam")  # pipeline order: the order the supervisor stops them
RAW_PREFIX = "fsd/raw/"
ERROR_COUNTS = ("rejected", "undecodable", "handler_errors", "invalid_output")
DROP_COUNTS = ("dropped_queue_full", "seq_gaps")
READY_TIMEOUT_S = 120.0
DRAIN_MAX_S = 60.0
KEEP_UP_BACKLOG_S = 1.0
PROGRESS_S = 2.0
_CLK_TCK = os.sysconf("SC_CLK_TCK")
_END_KEYS = (keys.STATE.key(), keys.CONES.key(), keys.SLAM_POSE.key())


def make_recording(track: str, seed: int, work: Path) -> Path:
    """`fsd sim` of one run into work/ (kept: the same seed gives the same bytes, so it is made once)."""
    path = work / f"sim-{Path(track).stem}-seed{seed}.mcap"
    if not path.exists():
        work.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.mcap")
        print(f"bench stack: simulating {track} (seed {seed}) into {path} ...", flush=True)
        subprocess.run([PY, "-m", "services.cli.main", "sim", "--track", track, "--driver", "truth",
                        "--seed", str(seed), "-o", str(tmp), "--quiet"],
                       check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        tmp.replace(path)
    return path


def raw_records(path: Path, seconds: float | None) -> list[Record]:
    """The recording's raw records (what the car's drivers receive), the first `seconds` of it (all: None)."""
    recs = [r for r in mcap_io.read_records(path) if r.key.startswith(RAW_PREFIX)]
    if seconds is not None and recs:
        end = recs[0].log_time + int(seconds * 1e9)
        recs = [r for r in recs if r.log_time <= end]
    return recs


def stack_overrides(tag: str) -> dict:
    """The car config with the devices replaced by nothing: the replay is the only input."""
    return {
        "interfaces.can.vehicle.interface": "virtual", "interfaces.can.vehicle.channel": f"bench-{tag}-vehicle",
        "interfaces.can.sensors.interface": "virtual", "interfaces.can.sensors.channel": f"bench-{tag}-sensors",
        "interfaces.vn300.kind": "udp", "interfaces.vn300.udp_port": free_port(socket.SOCK_DGRAM),
        "services.lidar.udp": False,
        "runtime.clock": "wall",
    }


def cpu_ticks(pid: int) -> int | None:
    """utime + stime of a process (all its threads) in clock ticks, None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[11]) + int(fields[12])


class Idle:
    """Whether every process but the router took no input between its last two health reports (1 Hz)."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup
        self._seen: dict[str, tuple[float, int, bool]] = {}  # name -> (health time, received, unchanged)

    def __call__(self) -> bool:
        for c in self.sup.children:
            if c.name == "router":
                continue
            if c.health is None:
                return False
            # the recorder also takes the health messages: its writer's queue says whether it is done
            n = int(c.health.counts.get("queued" if c.name == "recorder" else "received", 0))
            last = self._seen.get(c.name)
            if last is None or last[0] != c.health_at:
                done = n == 0 if c.name == "recorder" else last is not None and last[1] == n
                self._seen[c.name] = (c.health_at, n, done)
        return all(self._seen.get(c.name, (0.0, 0, False))[2] for c in self.sup.children if c.name != "router")


class EndWatch:
    """Arrival (monotonic) of the newest end product (state, cones, SLAM pose): when the stack has drained."""

    def __init__(self) -> None:
        self.last = 0.0

    def __call__(self, sample: object) -> None:
        self.last = time.monotonic()


def _counted(records: Iterable[Record], done: list[int]) -> Iterator[Record]:
    for r in records:
        yield r
        done[0] += 1


def _wait_ready(sup: Supervisor, timeout_s: float) -> None:
    """Every child but the router reported health (imports done, session open, subscribed)."""
    deadline = time.monotonic() + timeout_s
    while True:
        sup.poll()
        waiting = [c.name for c in sup.children if c.name != "router" and c.health is None]
        if not waiting:
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"no health from {', '.join(waiting)} within {timeout_s:.0f} s")
        time.sleep(0.1)


def run_speed(records: list[Record], speed: float, work: Path, overrides: dict, timeout_s: float) -> dict:
    """One replay at `speed` through the supervised stack (module doc); the measured figures."""
    tag = f"x{speed:g}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rec_path = work / f"stack-{tag}.mcap"
    rec_path.unlink(missing_ok=True)
    recorder = ("recorder", [PY, "-m", "services.cli.main", "record", "-o", str(rec_path), "--connect", endpoint,
                             "--connect-timeout", "60"])
    env = {"FSD_CONFIG_OVERRIDES": json.dumps({**stack_overrides(f"{os.getpid()}-{tag}"), **overrides})}
    sup = Supervisor(SERVICES, endpoint=endpoint, log_dir=work / f"logs-{tag}", extra=[recorder], env=env,
                     standby=False)
    session = None
    try:
        sup.start()
        _wait_ready(sup, READY_TIMEOUT_S)
        session = zsession.open_client(endpoint, timeout_s=10.0)
        watch = EndWatch()
        for k in _END_KEYS:
            session.declare_subscriber(k, watch)
        pids = {c.name: c.proc.pid for c in sup.children if c.proc is not None}
        cpu0 = {n: cpu_ticks(p) for n, p in pids.items()}
        own0 = os.times()
        done, stop = [0], threading.Event()
        span_s = (records[-1].log_time - records[0].log_time) / 1e9
        t0 = time.monotonic()
        th = threading.Thread(target=replay, args=(session, _counted(records, done), speed), kwargs={"stop": stop},
                              name="replay", daemon=True)
        th.start()
        next_line = t0 + PROGRESS_S
        while th.is_alive():
            th.join(0.1)
            sup.poll()
            now = time.monotonic()
            if now - t0 > timeout_s:
                stop.set()
            if now >= next_line:
                next_line = now + PROGRESS_S
                print(f"bench stack {tag}: replayed {done[0]}/{len(records)} records, {now - t0:5.1f} s of "
                      f"{span_s / speed:.1f} s", flush=True)
        t_replayed = time.monotonic()
        cpu_mid, own1 = {n: cpu_ticks(p) for n, p in pids.items()}, os.times()
        idle = Idle(sup)
        while not idle() and time.monotonic() - t_replayed < DRAIN_MAX_S:
            sup.poll()
            time.sleep(0.05)
            if time.monotonic() >= next_line:
                next_line = time.monotonic() + PROGRESS_S
                print(f"bench stack {tag}: replayed; draining the backlog, {time.monotonic() - t_replayed:4.1f} s "
                      f"(at most {DRAIN_MAX_S:.0f} s)", flush=True)
        t_end = time.monotonic()
        backlog = max(0.0, watch.last - t_replayed)
        drained = idle()
        cpu1 = {n: cpu_ticks(p) for n, p in pids.items()}
        health = {c.name: c.health for c in sup.children if c.health is not None}  # idle: the final counts
        restarts = {c.name: c.restarts for c in sup.children}
    finally:
        if session is not None:
            session.close()
        sup.shutdown()
    wall = t_replayed - t0
    cpu, cpu_all = _cpu_pct(cpu0, cpu_mid, wall), _cpu_pct(cpu0, cpu1, wall)
    own = (own1.user + own1.system) - (own0.user + own0.system)
    res = {"speed": speed, "records": len(records), "replayed": done[0], "data_s": round(span_s, 2),
           "replay_wall_s": round(wall, 2), "backlog_s": round(backlog, 2),
           "drain_wall_s": round(t_end - t_replayed, 2), "drained": drained,
           "cpu_pct": cpu, "cpu_pct_total": round(sum(cpu.values()), 1),
           "cpu_pct_with_backlog": cpu_all, "cpu_pct_with_backlog_total": round(sum(cpu_all.values()), 1),
           "cpu_pct_replayer": round(100.0 * own / wall, 1), "restarts": restarts,
           "services": {n: _service_figures(h) for n, h in sorted(health.items())}}
    res |= analyse(rec_path, records)
    res["errors_total"] = sum(s["errors"] for s in res["services"].values())
    res["drops_total"] = sum(s["drops"] for s in res["services"].values()) + res["raw_not_recorded"]
    res["keeps_up"] = (res["errors_total"] == 0 and res["drops_total"] == 0 and not any(restarts.values())
                       and drained and backlog < KEEP_UP_BACKLOG_S)
    return res


def _cpu_pct(before: dict[str, int | None], after: dict[str, int | None], wall_s: float) -> dict[str, float]:
    """% of one core per process between two cpu_ticks snapshots, over wall_s (a process gone: left out)."""
    return {n: round(100.0 * (after[n] - before[n]) / _CLK_TCK / wall_s, 1) for n in before  # type: ignore[operator]
            if before[n] is not None and after.get(n) is not None}


def _service_figures(h) -> dict:
    """One process's last health: messages in and out, errors by reason, drops, its handle latency."""
    c = {k: int(v) for k, v in h.counts.items()}
    errors = {k: v for k, v in c.items() if v and (k.startswith("rejected.") or k in ERROR_COUNTS[1:])}
    drops = {k: c[k] for k in DROP_COUNTS if c.get(k)}
    return {"in": c.get("received", 0), "out": c.get("published", 0),
            "errors": c.get("rejected", 0) + sum(c.get(k, 0) for k in ERROR_COUNTS[1:]), "error_counts": errors,
            "drops": sum(drops.values()), "drop_counts": drops,
            "handle_ms_p50": _num(h.latency_p50_ms), "handle_ms_p99": _num(h.latency_p99_ms),
            "last_error": h.last_error}


def _num(v: float) -> float | None:
    return None if v != v else round(float(v), 3)


def _pct(x: list[float]) -> dict:
    if not x:
        return {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
    a = np.asarray(x) * 1e3
    p50, p99 = np.percentile(a, [50, 99])
    return {"n": len(a), "p50_ms": round(float(p50), 2), "p99_ms": round(float(p99), 2),
            "max_ms": round(float(a.max()), 2)}


def analyse(rec_path: Path, replayed: list[Record]) -> dict:
    """From the stack's recording: outputs per key, raw records lost, the end-to-end latencies (module doc)."""
    orig = {(r.key, r.seq): r.log_time for r in replayed}
    arrivals: dict[str, list[tuple[int, int]]] = {"drive": [], "lidar": []}  # (car receive time, bench arrival)
    outs: dict[str, list[tuple[int, int]]] = {}  # key -> (stamp, arrival)
    counts: dict[str, int] = {}
    raw_seen = 0
    lidar_key = keys.RAW_OUSTER_LIDAR.key()
    for r in mcap_io.read_records(rec_path):
        counts[r.key] = counts.get(r.key, 0) + 1
        if r.key.startswith(RAW_PREFIX):
            t_car = orig.get((r.key, r.seq))
            if t_car is None:
                continue
            raw_seen += 1
            if r.key == lidar_key:
                arrivals["lidar"].append((t_car, r.log_time))
            elif r.key.startswith(("fsd/raw/can/", "fsd/raw/vn300")):
                arrivals["drive"].append((t_car, r.log_time))
        elif r.key in _END_KEYS:
            if r.key == keys.STATE.key() and _not_initialised(r):
                continue
            outs.setdefault(r.key, []).append((r.stamp, r.log_time))
    lat_state = _latencies(outs.get(keys.STATE.key(), []), arrivals["drive"], strictly_after=True)
    lat_cones = _latencies(outs.get(keys.CONES.key(), []), arrivals["lidar"], strictly_after=False)
    lat_pose = _latencies(outs.get(keys.SLAM_POSE.key(), []), arrivals["lidar"], strictly_after=False)
    return {"recorded": dict(sorted(counts.items())), "raw_not_recorded": len(replayed) - raw_seen,
            "latency": {"raw_to_state": _pct(lat_state), "raw_to_cones": _pct(lat_cones),
                        "raw_to_slam_pose": _pct(lat_pose)}}


def _not_initialised(r: Record) -> bool:
    try:
        return bool(decode(r.key, r.payload).flags & StateFlags.NOT_INITIALISED)
    except SchemaError:
        return True


def _latencies(outputs: list[tuple[int, int]], raw: list[tuple[int, int]], strictly_after: bool) -> list[float]:
    """Per output (stamp, arrival): its arrival minus that of the first raw packet the car received after
    (strictly_after) or at its stamp, in seconds; outputs with no such packet are left out."""
    raw.sort()
    t_car = [t for t, _ in raw]
    out = []
    for stamp, arrival in outputs:
        i = bisect.bisect_right(t_car, stamp) if strictly_after else bisect.bisect_left(t_car, stamp)
        if i < len(raw):
            out.append((arrival - raw[i][1]) / 1e9)
    return out


def format_report(results: list[dict]) -> str:
    lines = []
    for res in results:
        lines.append(f"speed x{res['speed']:g}: {res['replayed']}/{res['records']} raw records, {res['data_s']} s of "
                     f"data in {res['replay_wall_s']} s, backlog {res['backlog_s']} s"
                     f"{'' if res['drained'] else ' (not drained: cut at ' + str(DRAIN_MAX_S) + ' s)'}, keeps up: "
                     f"{'yes' if res['keeps_up'] else 'NO'}")
        lines.append(f"  CPU % of one core during the replay: {res['cpu_pct_total']} in all ("
                     + ", ".join(f"{n} {v}" for n, v in res["cpu_pct"].items())
                     + f"); with the backlog {res['cpu_pct_with_backlog_total']}; replayer {res['cpu_pct_replayer']}")
        lines.append(f"  {'process':<10}{'in':>9}{'out':>9}{'errors':>8}{'drops':>7}{'handle p50/p99 ms':>20}"
                     "  problems")
        for n, s in res["services"].items():
            probs = ", ".join(f"{k} {v}" for k, v in {**s["error_counts"], **s["drop_counts"]}.items())
            hp = f"{s['handle_ms_p50']}/{s['handle_ms_p99']}"
            lines.append(f"  {n:<10}{s['in']:>9}{s['out']:>9}{s['errors']:>8}{s['drops']:>7}{hp:>20}  {probs}")
        lat = res["latency"]
        lines.append("  latency ms (p50 / p99 / max, n): " + "; ".join(
            f"{k.replace('raw_to_', 'raw->')} {v['p50_ms']} / {v['p99_ms']} / {v['max_ms']} ({v['n']})"
            for k, v in lat.items()))
        lines.append(f"  errors {res['errors_total']}, drops {res['drops_total']} (raw not recorded "
                     f"{res['raw_not_recorded']}), restarts {sum(res['restarts'].values())}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fsd bench stack", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speed", type=float, nargs="+", default=[1.0, 2.0, 4.0], help="replay speeds (default 1 2 4)")
    ap.add_argument("--seconds", type=float, help="replay only the first S seconds of the recording")
    ap.add_argument("--recording", help="a recording with raw keys (default: `fsd sim` of --track, made once)")
    ap.add_argument("--track", default="autocross", help="the simulated run's track (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="its seed")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="car-config override")
    ap.add_argument("--work-dir", default="runs/bench-stack", help="recordings and logs (default %(default)s)")
    ap.add_argument("--timeout", type=float, default=300.0, help="stop a replay after this many seconds")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    if any(not s > 0 for s in args.speed):
        ap.error("--speed must be > 0")
    work = Path(args.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    overrides = carconfig.parse_set(args.set)
    carconfig.load(None, overrides)  # a bad override fails here, before anything starts
    path = Path(args.recording) if args.recording else make_recording(args.track, args.seed, work)
    records = raw_records(path, args.seconds)
    if not records:
        ap.error(f"{path}: no raw records")
    results = []
    for speed in args.speed:
        results.append(run_speed(records, speed, work, overrides, args.timeout))
        print(format_report(results[-1:]), flush=True)
    out = {"recording": str(path), "seconds": args.seconds, "overrides": overrides, "cpus": os.cpu_count(),
           "load_avg_1m": round(os.getloadavg()[0], 2), "results": results}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
