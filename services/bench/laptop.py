"""`fsd bench laptop`: the car with laptops on a pit-lane link, against the same car with none.

The car: the router (deploy/zenoh/router.json5: auth, ACL, the laptop's QoS and downsampling) listening on TCP
for the car and on TLS for the laptops, the estimator in its Node shell, the recorder, and a player that
publishes the synthetic drive's sensor messages in real time (the users gateway, ins and sim, as on the car)
plus a point cloud of POINTS_N points at POINTS_HZ (user lidar), every publisher as the services declare them
(schemas/keys.py PRIORITIES, BLOCK). Each laptop: a Zenoh client (user laptop, TLS with the test certificates)
subscribed to fsd/** through its own link model (services/bench/link_model.py: 2 MB/s, 50 +- 20 ms), which
stalls for STALL_S and later drops the connection for DOWN_S.

Figures, per run: the estimator's measurement -> state latency (core handed the message that released the
state -> the state's arrival at a car-side subscriber, one monotonic clock) p50/p99 and the node's own health
p99; the longest a car publisher's put() took (a blocked service shows here); the recording's losses (messages
published on the car and missing from the MCAP, seq gaps); per laptop the states received, the state rate
while the link flows, and how long after the stall and after the link's return its newest state was fresh
again (< FRESH_S old).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from schemas import keys, peek_header
from services.bench.link_model import LinkModel, LinkProfile
from services.runtime import zsession
from services.runtime.loopback import free_port, port_open

ROOT = Path(__file__).resolve().parents[2]
ROUTER_CONFIG = ROOT / "deploy" / "zenoh" / "router.json5"
MAKE_CERTS = ROOT / "deploy" / "certs" / "make_test_certs.sh"
USERS = ("gateway", "ins", "lidar", "estimator", "slam", "sim", "recorder", "laptop")
PIT_LANE = LinkProfile(delay_s=0.05, jitter_s=0.02, rate_bps=2e6)
POINTS_HZ = 10.0
POINTS_N = 16384  # 16384 points x 30 B: ~0.5 MB a sweep, 5 MB/s on the car, 1 MB/s at the laptop's 2 Hz
# the laptop's listener as in deploy/zenoh/router.json5: a small kernel send buffer, so that a stalled link holds
# ~64 KB of old samples at the router (the rest is dropped by the router's queue) instead of megabytes
LAPTOP_LISTEN = "#so_sndbuf=65536"
FRESH_S = 0.5  # a laptop's state younger than this (against its arrival on the car) is fresh
SETTLE_S = 1.0  # declarations propagate before the player starts
OWNER = (("fsd/sensor/lidar/", "lidar"), ("fsd/truth/", "sim"), ("fsd/sensor/imu", "ins"),
         ("fsd/sensor/gnss/", "ins"), ("fsd/sensor/heading", "ins"), ("fsd/sensor/ins", "ins"),
         ("fsd/ref/", "ins"), ("fsd/", "gateway"))


@dataclass(frozen=True)
class Scenario:
    laptops: int = 1
    seconds: float = 20.0
    stall_at_s: float = 4.0
    stall_s: float = 5.0
    disconnect_at_s: float = 14.0  # 5 s after the stall ends: the stall's recovery is measured on its own
    down_s: float = 1.0
    profile: LinkProfile = PIT_LANE
    laptop_qos: bool = True  # False: without the router's laptop rules (the control case: the car blocks)


@dataclass
class Laptop:
    """One laptop: its link, its session and what arrived (key, stamp, monotonic ns)."""

    link: LinkModel
    session: zenoh.Session | None = None
    arrivals: list[tuple[str, int, int]] = field(default_factory=list)
    thread: threading.Thread | None = None

    def receive(self, sub: zenoh.Subscriber) -> None:
        for s in sub.handler:
            key = str(s.key_expr)
            self.arrivals.append((key, peek_header(s.payload.to_bytes(), key).stamp, time.monotonic_ns()))


def _open_laptop(stack: ExitStack, profile: LinkProfile, port: int, password: str, ca: str) -> Laptop:
    link = stack.enter_context(LinkModel(("127.0.0.1", port), profile))
    lap = Laptop(link)
    lap.session = _laptop_session(link.port, password, Path(ca))
    stack.callback(lap.session.close)
    sub = lap.session.declare_subscriber(keys.EVERYTHING, zenoh.handlers.FifoChannel(1 << 16))
    stack.callback(sub.undeclare)
    threading.Thread(target=lap.receive, args=(sub,), daemon=True).start()
    return lap


def _laptops_main(sc: Scenario, port: int, password: str, ca: str, ready, start, out: str) -> None:
    """The laptops in their own process (their links and sessions must not take the car's GIL): connect, say
    ready, take t0 (CLOCK_MONOTONIC is the machine's, shared with the car's process), stall and drop the links
    on schedule, and write what arrived to `out` as JSON."""
    with ExitStack() as stack:
        laptops = [_open_laptop(stack, sc.profile, port, password, ca) for _ in range(sc.laptops)]
        ready.set()
        t0 = start.get(timeout=60.0)
        time.sleep(max(0.0, t0 + sc.stall_at_s - time.monotonic()))
        for lap in laptops:
            lap.link.stall(sc.stall_s)
        time.sleep(max(0.0, t0 + sc.disconnect_at_s - time.monotonic()))
        for lap in laptops:
            lap.link.disconnect(sc.down_s)
        time.sleep(max(0.0, t0 + sc.seconds + 1.0 - time.monotonic()))
        result = [{"arrivals": lap.arrivals, "link": asdict(lap.link.stats)} for lap in laptops]
    Path(out).write_text(json.dumps(result))


def _owner(key: str) -> str:
    return next(user for prefix, user in OWNER if key.startswith(prefix))


def _certs(out: Path) -> None:
    subprocess.run(["bash", str(MAKE_CERTS), str(out)], check=True, capture_output=True)


def _router(tmp: Path, car_ep: str, laptop_ep: str, passwords: dict[str, str],
            laptop_qos: bool = True) -> subprocess.Popen:
    (tmp / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    cfg = zenoh.Config.from_file(str(ROUTER_CONFIG))
    for path, value in {
        "transport/auth/usrpwd/dictionary_file": str(tmp / "users.txt"),
        "transport/link/tls/listen_certificate": str(tmp / "router.pem"),
        "transport/link/tls/listen_private_key": str(tmp / "router-key.pem"),
    }.items():
        cfg.insert_json5(path, json.dumps(value))
    if not laptop_qos:
        cfg.insert_json5("qos/network", "[]")
        cfg.insert_json5("downsampling", "[]")
    (tmp / "router.json5").write_text(str(cfg))
    return subprocess.Popen([sys.executable, "-m", "services.runtime.router", "--listen", car_ep, "--listen",
                             laptop_ep, "--config", str(tmp / "router.json5")],
                            stdout=subprocess.DEVNULL, start_new_session=True)


def _laptop_session(port: int, password: str, ca: Path) -> zenoh.Session:
    cfg = zsession.make_config("client", connect=[f"tls/127.0.0.1:{port}"], user="laptop", password=password,
                               tls_ca=str(ca))
    # a laptop is another host: on this one zenoh would hand every payload over 3 KB through shared memory,
    # past the link model (the TCP link then carries only the references)
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    return zenoh.open(cfg)


def _points_payloads(n: int, count: int) -> list[bytes]:
    from schemas import encode
    from schemas.codec import Header
    from schemas.messages import PointCloud

    rng = np.random.default_rng(0)
    msg = PointCloud(xyz=rng.normal(0, 10, (n, 3)).astype("<f4"), intensity=np.ones(n, "<f4"),
                     ring=np.zeros(n, "<u2"), time_offset_ns=np.zeros(n, "<i8"))
    out = []
    for i in range(count):
        msg.header = Header(stamp=i + 1, seq=i + 1)
        out.append(encode(msg, keys.LIDAR_POINTS.key()))
    return out


class Car:
    """The car of the scenario: router, estimator node, recorder, player; the laptops on their links."""

    def __init__(self, sc: Scenario, tmp: Path) -> None:
        from services.bench.estimator_drive import DriveSpec, make_drive
        from services.bench.estimator_records import GEOMETRY, settings_for, to_records

        self.sc, self.tmp = sc, tmp
        spec = DriveSpec(duration_s=sc.seconds + SETTLE_S + 2.0)
        self.records = sorted(to_records(make_drive(spec)), key=lambda r: r.log_time)
        self.settings, self.geometry = settings_for(spec), GEOMETRY
        self.passwords = {u: secrets.token_hex(12) for u in USERS}
        self.car_port, self.laptop_port = free_port(), free_port()
        self.handled: dict[int, int] = {}  # state stamp -> monotonic ns its releasing message reached the core
        self.car_state: dict[int, int] = {}  # state stamp -> monotonic ns it reached a car-side subscriber
        self.put_s: list[float] = []
        self.published: Counter[str] = Counter()
        self.laptops: list[dict] = []  # per laptop: what arrived, the link's counts (from the laptop process)

    def session(self, user: str) -> zenoh.Session:
        return zsession.open_client(f"tcp/127.0.0.1:{self.car_port}", timeout_s=10.0, user=user,
                                    password=self.passwords[user])

    def run(self) -> dict:
        from services.estimator.core import EstimatorCore
        from services.recorder.live import LiveRecorder
        from services.runtime.node import Node

        _certs(self.tmp)
        router = _router(self.tmp, f"tcp/127.0.0.1:{self.car_port}", f"tls/127.0.0.1:{self.laptop_port}{LAPTOP_LISTEN}",
                         self.passwords, self.sc.laptop_qos)
        with ExitStack() as stack:
            stack.callback(_stop, router)
            deadline = time.monotonic() + 20.0
            while not (port_open(self.car_port) and port_open(self.laptop_port)):
                if router.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("the router did not start")
                time.sleep(0.05)
            rec_session, node_session = self.session("recorder"), self.session("estimator")
            stack.callback(rec_session.close)
            stack.callback(node_session.close)
            rec = LiveRecorder(rec_session, str(self.tmp / "car.mcap"), fsync=False)
            rec.start()
            stack.callback(rec.stop)
            core = EstimatorCore(self.settings, self.geometry)
            core.handle = self._timed(core.handle)  # type: ignore[method-assign]
            node = Node(core, node_session, name="estimator")
            node.start()
            stack.callback(node.stop)
            self._car_subscriber(stack)
            laptops, start = self._laptops(stack)
            time.sleep(SETTLE_S)
            t0 = time.monotonic()
            start.put(t0)
            threads = [threading.Thread(target=self._play, args=(t0,), daemon=True),
                       threading.Thread(target=self._points, args=(t0,), daemon=True)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            time.sleep(0.5)  # the last states reach the recorder
            health = node.health()
            if laptops is not None:
                laptops.join(30.0)
        out = self.tmp / "laptops.json"
        self.laptops = json.loads(out.read_text()) if out.exists() else []
        return self._figures(health, self.tmp / "car.mcap", t0)

    # --- the parts ------------------------------------------------------------------------------------------
    def _timed(self, handle):
        def timed(key, msg):
            t = time.monotonic_ns()
            out = handle(key, msg)
            for k, m in out:
                if k == keys.STATE.key():
                    self.handled[m.header.stamp] = t
            return out
        return timed

    def _car_subscriber(self, stack: ExitStack) -> None:
        s = self.session("slam")
        stack.callback(s.close)
        sub = s.declare_subscriber(keys.STATE.key(), zenoh.handlers.FifoChannel(1 << 16))
        stack.callback(sub.undeclare)

        def take() -> None:
            for sample in sub.handler:
                self.car_state[peek_header(sample.payload.to_bytes()).stamp] = time.monotonic_ns()
                self.published["fsd/state"] += 1
        threading.Thread(target=take, daemon=True).start()

    def _laptops(self, stack: ExitStack):
        """The laptop process, connected and waiting for t0 (None without laptops), and its start queue."""
        ctx = multiprocessing.get_context("spawn")
        start = ctx.Queue()
        if not self.sc.laptops:
            return None, start
        ready = ctx.Event()
        proc = ctx.Process(target=_laptops_main, daemon=True,
                           args=(self.sc, self.laptop_port, self.passwords["laptop"], str(self.tmp / "ca.pem"),
                                 ready, start, str(self.tmp / "laptops.json")))
        proc.start()
        stack.callback(proc.kill)
        if not ready.wait(60.0):
            raise RuntimeError("the laptops did not connect")
        return proc, start

    def _put(self, sessions: dict[str, zenoh.Session], pubs: dict[str, zenoh.Publisher], key: str,
             payload: bytes) -> None:
        pub = pubs.get(key)
        if pub is None:
            user = _owner(key)
            if user not in sessions:
                sessions[user] = self.session(user)
            pub = pubs[key] = sessions[user].declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK,
                priority=getattr(zenoh.Priority, keys.priority_for(key)))
        t = time.perf_counter()
        pub.put(payload)
        self.put_s.append(time.perf_counter() - t)
        self.published[key] += 1

    def _play(self, t0: float) -> None:
        sessions: dict[str, zenoh.Session] = {}
        pubs: dict[str, zenoh.Publisher] = {}
        rec0 = self.records[0].log_time
        for r in self.records:
            due = t0 + (r.log_time - rec0) / 1e9
            if due > t0 + self.sc.seconds:
                break
            time.sleep(max(0.0, due - time.monotonic()))
            self._put(sessions, pubs, r.key, r.payload)
        for s in sessions.values():
            s.close()

    def _points(self, t0: float) -> None:
        sessions: dict[str, zenoh.Session] = {}
        pubs: dict[str, zenoh.Publisher] = {}
        for i, payload in enumerate(_points_payloads(POINTS_N, int(self.sc.seconds * POINTS_HZ))):
            time.sleep(max(0.0, t0 + i / POINTS_HZ - time.monotonic()))
            self._put(sessions, pubs, keys.LIDAR_POINTS.key(), payload)
        for s in sessions.values():
            s.close()

    # --- figures --------------------------------------------------------------------------------------------
    def _figures(self, health, mcap: Path, t0: float) -> dict:
        from services.recorder.mcap_io import read_records

        lat = [(self.car_state[s] - t) / 1e6 for s, t in self.handled.items() if s in self.car_state]
        a = np.asarray(lat[20:], float)
        recorded: Counter[str] = Counter()
        gaps = 0
        last: dict[str, int] = {}
        for r in read_records(str(mcap)):
            recorded[r.key] += 1
            if r.key in last and r.seq > last[r.key] + 1:
                gaps += r.seq - last[r.key] - 1
            last[r.key] = r.seq
        lost = {k: n - recorded[k] for k, n in self.published.items() if recorded[k] < n}
        puts = np.asarray(self.put_s, float) * 1e3
        car = {
            "states": int(a.size),
            "latency_p50_ms": _r(np.percentile(a, 50)) if a.size else None,
            "latency_p99_ms": _r(np.percentile(a, 99)) if a.size else None,
            "node_latency_p99_ms": _r(health.latency_p99_ms),
            "put_p99_ms": _r(np.percentile(puts, 99)), "put_max_ms": _r(puts.max()),
            "published": sum(self.published.values()), "recording_lost": sum(lost.values()), "lost_by_key": lost,
            "recording_seq_gaps": gaps,
        }
        return {"scenario": {**asdict(self.sc), "profile": asdict(self.sc.profile)}, "car": car,
                "laptops": [self._laptop_figures(lap, t0) for lap in self.laptops]}

    def _laptop_figures(self, lap: dict, t0: float) -> dict:
        sc = self.sc
        t0_ns = int(t0 * 1e9)
        arrivals = lap["arrivals"]
        states = [(stamp, t) for k, stamp, t in arrivals if k == keys.STATE.key() and stamp in self.car_state]
        flowing = [t for _, t in states if t < t0_ns + sc.stall_at_s * 1e9]
        span = (flowing[-1] - flowing[0]) / 1e9 if len(flowing) > 1 else 0.0

        def fresh_after(t_ns: float) -> float | None:
            for stamp, t in states:
                if t >= t_ns and (t - self.car_state[stamp]) / 1e9 < FRESH_S:
                    return _r((t - t_ns) / 1e9)
            return None
        return {
            "received": len(arrivals), "states": len(states),
            "state_hz_flowing": _r((len(flowing) - 1) / span) if span else None,
            "points": sum(1 for k, _, _ in arrivals if k == keys.LIDAR_POINTS.key()),
            "fresh_after_stall_s": fresh_after(t0_ns + (sc.stall_at_s + sc.stall_s) * 1e9),
            "fresh_after_return_s": fresh_after(t0_ns + (sc.disconnect_at_s + sc.down_s) * 1e9),
            "link": lap["link"],
        }


def _median_run(runs: list[dict]) -> dict:
    """The run with the median estimator latency p99 among repeats, with every repeat's p99 beside it."""
    ranked = sorted(runs, key=lambda r: r["car"]["latency_p99_ms"] or 0.0)
    best = ranked[len(ranked) // 2]
    best["car"]["latency_p99_ms_runs"] = [r["car"]["latency_p99_ms"] for r in runs]
    best["car"]["recording_lost_runs"] = [r["car"]["recording_lost"] for r in runs]
    return best


def _r(x: float) -> float:
    return round(float(x), 3)


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(5.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def run_scenario(sc: Scenario) -> dict:
    """One run of the scenario in a fresh temporary folder (certificates, dictionary, recording)."""
    if not (shutil.which("openssl") and shutil.which("bash")):
        raise RuntimeError("needs bash and openssl for the test certificates")
    with tempfile.TemporaryDirectory(prefix="fsd-laptop-") as tmp:
        return Car(sc, Path(tmp)).run()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fsd bench laptop", description=__doc__.split("\n\n")[0])
    ap.add_argument("--laptops", type=int, nargs="+", default=[0, 1, 2, 3], help="laptop counts to run (0: none)")
    ap.add_argument("--seconds", type=float, default=20.0,
                    help="of the drive (>= 19): a 5 s stall from 4 s, a 1 s disconnect 5 s after the stall")
    ap.add_argument("--repeat", type=int, default=1, help="runs per laptop count, interleaved; the median p99 counts")
    ap.add_argument("--no-laptop-qos", action="store_true",
                    help="without the router's laptop rules (QoS overwrite, downsampling): the control case")
    ap.add_argument("--json", action="store_true", help="print the results as JSON only")
    args = ap.parse_args(argv)
    base = Scenario()
    shortest = base.disconnect_at_s + base.down_s + 4.0
    if args.seconds < shortest:
        ap.error(f"--seconds: at least {shortest:g} (a 5 s stall from 4 s, the link cut at "
                 f"{base.disconnect_at_s:g} s for 1 s, then 4 s to see the laptops fresh again)")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # unwind: the router and the laptops stop too
    runs = []
    for i in range(args.repeat):
        for n in args.laptops:
            runs.append(run_scenario(Scenario(laptops=n, seconds=args.seconds, laptop_qos=not args.no_laptop_qos)))
            car = runs[-1]["car"]
            print(f"run {i + 1}/{args.repeat}, {n} laptops: p99 {car['latency_p99_ms']} ms, lost "
                  f"{car['recording_lost']}, {json.dumps(runs[-1]['laptops'])}", file=sys.stderr, flush=True)
    results = [_median_run([r for r in runs if r["scenario"]["laptops"] == n]) for n in args.laptops]
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    base = results[0]["car"]
    print(f"{'laptops':>7} {'lat p50':>8} {'lat p99':>8} {'vs 0':>6} {'node p99':>8} {'put max':>8} {'lost':>5} "
          f"{'state Hz':>8} {'fresh after stall/return s':>27}  (machine: {os.cpu_count()} cores)")
    for res in results:
        car, laps = res["car"], res["laptops"]
        rel = (car["latency_p99_ms"] / base["latency_p99_ms"] - 1) * 100 if base["latency_p99_ms"] else float("nan")
        fresh = " ".join(f"{lap['fresh_after_stall_s']}/{lap['fresh_after_return_s']}" for lap in laps) or "-"
        hz = " ".join(str(lap["state_hz_flowing"]) for lap in laps) or "-"
        print(f"{res['scenario']['laptops']:>7} {car['latency_p50_ms']:>8} {car['latency_p99_ms']:>8} {rel:>+5.1f}% "
              f"{car['node_latency_p99_ms']:>8} {car['put_max_ms']:>8} {car['recording_lost']:>5} {hz:>8} "
              f"{fresh:>27}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
