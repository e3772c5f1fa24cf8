"""`fsd up`: a Zenoh router on loopback and each service as its own OS process, restarted when it dies.

Children run in their own process group with PR_SET_PDEATHSIG, so even a SIGKILLed supervisor leaves no
orphan; on SIGINT/SIGTERM the children get SIGTERM, then SIGKILL after a grace period, in stages (producers
first, each service after the one before it, the recorder after them, the router last: `shutdown`). The status
table is built from the services' health messages (rates, errors) and the supervisor's own process bookkeeping.

Restart timing: each service has a warm spare (services/runtime/standby.py: its imports done, waiting on stdin),
started SPARE_AFTER_S after the running process's first health; when the service dies the spare takes over at
the next poll (0.1 s), no backoff for a first restart, then a new spare is made. A crash loop still backs off
(BACKOFF_S from the second restart in a row).

Latched keys: the supervisor keeps the last sample of each (services/runtime/latch.py) and answers queries on it,
so a restarted service finds its latched state (SLAM's map, the estimator's filter snapshot, which no other
service subscribes to) whatever else runs; `fsd up` starts no recorder by default.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import zenoh

from schemas import SchemaError, decode, keys
from schemas.messages import Health
from services.runtime import zsession
from services.runtime.latch import Latch

BACKOFF_S = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0)
SPARE_AFTER_S = 1.0  # a service's warm spare starts this long after the running process's first health
SPARE_MAX_FAILURES = 3  # spares that died before use: then that service restarts cold
HOLD_MAX_S = 60.0  # hold_oneshot: start the one-shot children at the latest this long after the others
STABLE_S = 30.0  # a child up this long has its backoff reset
GRACE_S = 1.5
INPUT_ERROR_EXIT = 2  # `fsd` exits 2 on bad input (config, track, device, credentials): a restart will not help


def _pdeathsig() -> None:
    """In the child: die with SIGTERM when the supervisor dies (Linux)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    restarts: int = 0
    started_at: float = 0.0
    next_start: float = 0.0
    last_exit: int | None = None
    health: Health | None = None
    health_at: float = 0.0
    log_path: Path | None = None
    backoff_i: int = field(default=0)
    oneshot: bool = False  # exits 0 when its job is done: not restarted
    finished: bool = False
    service: bool = False  # one of the services (`fsd service NAME`), not the router, an extra or a one-shot
    standby_argv: list[str] | None = None  # the warm spare's command (services only)
    spare: subprocess.Popen | None = None
    spare_failures: int = 0

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def _keep_latched(sub: zenoh.Subscriber, latch: Latch) -> None:
    for sample in sub.handler:
        latch.keep(str(sample.key_expr), sample.payload.to_bytes())


class Supervisor:
    def __init__(
        self,
        services: Sequence[str],
        endpoint: str = zsession.DEFAULT_ENDPOINT,
        start_router: bool = True,
        config_path: str | None = None,
        log_dir: str | os.PathLike | None = None,
        status_file: str | os.PathLike | None = None,
        extra: Sequence[tuple[str, list[str]]] = (),
        oneshot: Sequence[tuple[str, list[str]]] = (),
        env: dict[str, str] | None = None,
        router_config: str | None = None,
        hold_oneshot: bool = False,
        fail_fast: bool = False,
        standby: bool = True,
    ) -> None:
        """hold_oneshot: start the one-shot children (`fsd run`'s simulator) only once every other child but the
        router has published its first health message (or after HOLD_MAX_S), so that a producer that starts
        quickly does not run ahead of consumers still importing their libraries.
        fail_fast (`fsd run`): a child that exits with INPUT_ERROR_EXIT, or a one-shot child that fails, stops
        everything instead of being restarted; `failure` then says which child and why (its log's last line)."""
        self.endpoint = endpoint
        self.env = dict(os.environ, **{zsession.ENV_CONNECT: endpoint, "PYTHONUNBUFFERED": "1"}, **(env or {}))
        if config_path:
            self.env["FSD_CAR_CONFIG"] = str(config_path)
        py = sys.executable
        self.children: list[Child] = []
        if start_router:
            argv = [py, "-m", "services.runtime.router", "--listen", endpoint]
            if router_config:
                argv += ["--config", router_config]
            self.children.append(Child("router", argv))
        for name in services:
            self.children.append(Child(name, [py, "-m", "services.cli.main", "service", name], service=True,
                                       standby_argv=[py, "-m", "services.runtime.standby", name] if standby else None))
        for name, argv in extra:
            self.children.append(Child(name, argv))
        for name, argv in oneshot:
            self.children.append(Child(name, argv, oneshot=True))
        self.log_dir = Path(log_dir) if log_dir else None
        self.status_file = Path(status_file) if status_file else None
        self.stop_event = threading.Event()
        self._session = None
        self._lock = threading.Lock()
        self.hold_oneshot = hold_oneshot
        self.fail_fast = fail_fast
        self.failure: str | None = None
        self.failure_exit: int | None = None
        self._t_start: float | None = None

    # --- processes ------------------------------------------------------------------------------------------
    def _popen(self, c: Child, argv: list[str], stdin: int = subprocess.DEVNULL) -> subprocess.Popen:
        out: int | TextIO = subprocess.DEVNULL
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            c.log_path = self.log_dir / f"{c.name}.log"
            out = open(c.log_path, "a")  # noqa: SIM115 - handed to the child
        proc = subprocess.Popen(
            argv, env=self.env, stdout=out, stderr=subprocess.STDOUT, stdin=stdin,
            start_new_session=True, preexec_fn=_pdeathsig,
        )
        if not isinstance(out, int):
            out.close()
        return proc

    def _spawn(self, c: Child) -> None:
        """Start the child: its warm spare takes over when it has one, else a new process."""
        spare, c.spare = c.spare, None
        c.proc = None
        if spare is not None and spare.poll() is None and spare.stdin is not None:
            try:
                spare.stdin.write(b"go\n")
                spare.stdin.close()
                c.proc = spare
            except OSError:
                self._drop(spare)
        if c.proc is None:
            c.proc = self._popen(c, c.argv)
        c.started_at = time.monotonic()

    def _tend_spare(self, c: Child, now: float) -> None:
        """A running service gets its warm spare once its process reported health (module doc)."""
        if c.standby_argv is None or c.spare_failures >= SPARE_MAX_FAILURES:
            return
        if c.spare is not None:
            if c.spare.poll() is not None:  # died before use (killed, or its build failed badly)
                c.spare_failures += 1
                c.spare = None
            return
        with self._lock:
            up = c.health is not None and getattr(c.health, "pid", None) == c.proc.pid  # type: ignore[union-attr]
        if up and now - c.started_at >= SPARE_AFTER_S and not self.stop_event.is_set():
            c.spare = self._popen(c, c.standby_argv, stdin=subprocess.PIPE)

    @staticmethod
    def _drop(proc: subprocess.Popen) -> None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(2.0)

    def _held(self, c: Child, now: float) -> bool:
        """A one-shot child not started yet while hold_oneshot waits for the others' first health."""
        if not (self.hold_oneshot and c.oneshot and c.started_at == 0.0):
            return False
        self._t_start = self._t_start if self._t_start is not None else now
        with self._lock:
            waiting = [o.name for o in self.children if not o.oneshot and o.name != "router" and o.health is None]
        if waiting and now - self._t_start > HOLD_MAX_S:
            print(f"[fsd up] starting {c.name} although {', '.join(waiting)} reported no health within "
                  f"{HOLD_MAX_S:.0f} s", file=sys.stderr, flush=True)
            return False
        return bool(waiting)

    def _check(self, c: Child, now: float) -> None:
        if c.proc is None:
            if now >= c.next_start and not self._held(c, now):
                self._spawn(c)
            return
        code = c.proc.poll()
        if code is None:
            if c.backoff_i and now - c.started_at > STABLE_S:
                c.backoff_i = 0
            self._tend_spare(c, now)
            return
        c.last_exit = code
        c.proc = None
        if c.oneshot and code == 0:
            c.finished = True
            c.next_start = float("inf")
            return
        why = self._last_words(c).removeprefix("fsd: ")
        if self.fail_fast and (code == INPUT_ERROR_EXIT or c.oneshot):
            self.failure = f"{c.name} exited with {code}" + (f": {why}" if why else "")
            self.failure_exit = code
            c.next_start = float("inf")
            self.stop_event.set()
            return
        # died: schedule a restart with backoff
        c.restarts += 1
        c.next_start = now + BACKOFF_S[min(c.backoff_i, len(BACKOFF_S) - 1)]
        c.backoff_i += 1
        print(f"[fsd up] {c.name} exited with {code}" + (f" ({why})" if why else "")
              + f"; restart #{c.restarts} in {c.next_start - now:.1f} s", file=sys.stderr, flush=True)

    @staticmethod
    def _last_words(c: Child) -> str:
        """The last non-empty line of the child's log (its `fsd: ...` line or the traceback's last), or ""."""
        if c.log_path is None:
            return ""
        try:
            with open(c.log_path, "rb") as f:
                f.seek(max(0, f.seek(0, os.SEEK_END) - 4096))
                lines = f.read().decode("utf-8", "replace").splitlines()
        except OSError:
            return ""
        return next((ln.strip() for ln in reversed(lines) if ln.strip()), "")[:300]

    def _on_health(self, sample: object) -> None:
        key = str(sample.key_expr)  # type: ignore[attr-defined]
        try:
            h = decode(key, sample.payload.to_bytes())  # type: ignore[attr-defined]
        except SchemaError:
            return
        if not isinstance(h, Health):
            return
        with self._lock:
            for c in self.children:
                if c.name == h.service:
                    c.health, c.health_at = h, time.monotonic()

    # --- status ---------------------------------------------------------------------------------------------
    def status(self) -> list[dict]:
        now = time.monotonic()
        rows = []
        with self._lock:
            for c in self.children:
                h = c.health if c.health and now - c.health_at < 3.0 else None
                rows.append({
                    "service": c.name,
                    "alive": c.alive,
                    "pid": c.proc.pid if c.alive and c.proc else None,
                    "restarts": c.restarts,
                    "last_exit": c.last_exit,
                    "uptime_s": round(now - c.started_at, 1) if c.alive else 0.0,
                    "in_hz": round(sum(h.in_rates.values()), 1) if h else None,
                    "out_hz": round(sum(h.out_rates.values()), 1) if h else None,
                    "errors": int(h.counts.get("rejected", 0) + h.counts.get("undecodable", 0)
                                  + h.counts.get("handler_errors", 0)) if h else None,
                    "last_error": h.last_error if h else "",
                })
        return rows

    @staticmethod
    def format_table(rows: list[dict]) -> str:
        head = (f"{'service':<12}{'alive':<7}{'pid':>8}{'restarts':>10}{'in Hz':>10}{'out Hz':>10}{'errors':>8}"
                "  last error")
        lines = [head, "-" * len(head)]
        for r in rows:
            def fmt(v: object) -> str:
                return "-" if v is None else str(v)
            lines.append(
                f"{r['service']:<12}{'yes' if r['alive'] else 'NO':<7}{fmt(r['pid']):>8}{r['restarts']:>10}"
                f"{fmt(r['in_hz']):>10}{fmt(r['out_hz']):>10}{fmt(r['errors']):>8}  {r['last_error'][:40]}"
            )
        return "\n".join(lines)

    def _write_status(self) -> None:
        if self.status_file:
            tmp = self.status_file.with_suffix(".tmp")
            tmp.write_text(json.dumps({"time": time.time(), "services": self.status()}))
            tmp.replace(self.status_file)

    # --- lifecycle ------------------------------------------------------------------------------------------
    def start(self) -> None:
        now = time.monotonic()
        for c in self.children:
            self._check(c, now)
        # the health subscription connects in the background: until the router is up (it may never be, e.g.
        # --no-router without one) the supervisor keeps supervising and the table shows process state only
        threading.Thread(target=self._subscribe_health, name="health-session", daemon=True).start()

    def _subscribe_health(self) -> None:
        try:
            session = zsession.open_client(self.endpoint, stop=self.stop_event)
            session.declare_subscriber(keys.HEALTH.pattern, self._on_health)
            # a holder of every latched key (module doc): the session owns the latch's queryables
            latch = Latch(session)
            for stream in keys.LATCHED:  # FIFOs, not callbacks: fsd/state comes at 200 Hz (services/runtime/node.py)
                sub = session.declare_subscriber(stream.pattern, zenoh.handlers.FifoChannel(1024))
                threading.Thread(target=_keep_latched, args=(sub, latch), name=f"latch-{stream.pattern}",
                                 daemon=True).start()
        except KeyboardInterrupt:  # stopped before a router answered
            return
        except Exception as e:
            print(f"[fsd up] no health subscription: {e}", file=sys.stderr)
            return
        with self._lock:
            if not self.stop_event.is_set():
                self._session, session = session, None
        if session is not None:  # shut down meanwhile
            session.close()

    def poll(self) -> None:
        now = time.monotonic()
        for c in self.children:
            self._check(c, now)
        self._write_status()

    def finished(self) -> bool:
        """True once every one-shot child has finished its job (False when there are none)."""
        shots = [c for c in self.children if c.oneshot]
        return bool(shots) and all(c.finished for c in shots)

    def run(self, show_table: bool = True, duration_s: float | None = None, table_period_s: float = 1.0,
            status_hook: Callable[[Supervisor], str | None] | None = None, linger_s: float = 0.0,
            poll_hook: Callable[[Supervisor], None] | None = None) -> int:
        """Supervise until SIGINT/SIGTERM, `duration_s`, or all one-shot children finished (+ `linger_s`).
        `status_hook` adds a line above each status table, `poll_hook` runs on every poll (10 Hz)."""
        from services.runtime.node import install_stop_signals

        install_stop_signals(self.stop_event)
        self.start()
        t_end = time.monotonic() + duration_s if duration_s else None
        next_table = 0.0
        finished_at: float | None = None
        tty = sys.stdout.isatty()
        try:
            while not self.stop_event.wait(0.1):
                self.poll()
                if poll_hook:
                    poll_hook(self)
                now = time.monotonic()
                if show_table and now >= next_table:
                    table = self.format_table(self.status())
                    extra = status_hook(self) if status_hook else None
                    if extra:
                        table = f"{extra}\n{table}"
                    print(("\x1b[H\x1b[2J" if tty else "") + table + ("" if tty else "\n"), flush=True)
                    next_table = now + (table_period_s if tty else 5 * table_period_s)
                if finished_at is None and self.finished():
                    finished_at = now
                if (t_end and now >= t_end) or (finished_at is not None and now - finished_at >= linger_s):
                    break
        finally:
            self.shutdown()
        return 0 if self.failure is None else 1

    def shutdown(self) -> None:
        self.stop_event.set()
        with self._lock:
            session, self._session = self._session, None
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        for c in self.children:  # the spares first: idle, nothing to say
            if c.spare is not None:
                self._drop(c.spare)
                c.spare = None
        # in stages, producers first: the one-shot children (the simulator), then each service in the order given
        # (a pipeline's order: what one flushes on its way out, e.g. the estimator's last states, still reaches
        # the next, e.g. the lidar's last scans waiting for them), then the other children (the recorder, which
        # records all that), the router last (so that everyone can say goodbye)
        services = [c for c in self.children if c.service]
        rest = [c for c in self.children if not (c.service or c.oneshot or c.name == "router")]
        stages = [[c for c in self.children if c.oneshot], *([c] for c in services), rest,
                  [c for c in self.children if c.name == "router"]]
        for stage in stages:
            self._terminate(stage)
        self._write_status()

    @staticmethod
    def _terminate(children: list[Child]) -> None:
        """SIGTERM, then SIGKILL what is left after GRACE_S."""
        for c in children:
            if c.alive and c.proc:
                try:
                    os.killpg(c.proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + GRACE_S
        for c in children:
            if c.proc is None:
                continue
            try:
                c.proc.wait(max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(c.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                c.proc.wait(2.0)
