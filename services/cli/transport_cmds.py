"""CLI verbs over the transport: record, replay, info, topics, echo, hz."""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import sys
import threading
import time

from schemas import SchemaError, decode, keys, to_plain
from services.common.errors import InputError
from services.recorder import mcap_io
from services.recorder.live import FLUSH_INTERVAL_S
from services.runtime import clock as runtime_clock
from services.runtime import zsession
from services.runtime.node import install_stop_signals


def add_connect(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", help=f"Zenoh endpoint (default ${zsession.ENV_CONNECT} or {zsession.DEFAULT_ENDPOINT})")
    p.add_argument("--connect-timeout", type=float, default=zsession.CLI_TIMEOUT_S, metavar="S",
                   help=f"give up after S seconds without a session (default {zsession.CLI_TIMEOUT_S:g})")


def open_session(args: argparse.Namespace, stop: threading.Event):
    """The verb's bounded session: ConnectError (one line, exit 2) without a router or with refused
    credentials; a SIGINT/SIGTERM while connecting ends the verb at once."""
    return zsession.open_client(args.connect, timeout_s=args.connect_timeout, stop=stop)


def _metadata(pairs: list[str]) -> dict[str, str] | None:
    """--meta KEY=VALUE pairs -> the recording's "fsd" metadata record."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise InputError(f"--meta {pair!r}: expected KEY=VALUE")
        out[key] = value
    return out or None


def cmd_record(args: argparse.Namespace) -> int:
    from services.recorder.live import LiveRecorder

    stop = threading.Event()
    install_stop_signals(stop)
    session = open_session(args, stop)
    clock = runtime_clock.make(args.clock, args.clock_file)
    clock.attach(session)
    rec = LiveRecorder(session, args.output, args.keyexpr or [keys.EVERYTHING], compression=args.compression,
                       clock=clock, fsync=not args.no_fsync, flush_interval_s=args.flush_interval,
                       metadata=_metadata(args.meta))
    rec.start()
    try:  # whatever ends the loop, the file is closed and the receiver threads end before the interpreter
        print(f"recording {', '.join(rec.keyexprs)} -> {args.output} (Ctrl-C to stop)", file=sys.stderr,
              flush=True)
        t_end = time.monotonic() + args.duration if args.duration else None
        while not stop.wait(0.2):
            if t_end and time.monotonic() >= t_end:
                break
            if args.count and rec.received >= args.count:
                break
    finally:
        rec.stop()
        session.close()
    print(json.dumps({"recorded": rec.received, "bytes": rec.bytes, "seq_gaps": rec.gaps.gaps}), flush=True)
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from services.recorder.replay import replay

    records = mcap_io.read_records(args.file, args.keys)  # a bad file is reported before connecting
    stop = threading.Event()
    install_stop_signals(stop)
    session = open_session(args, stop)
    speed = None if args.fast else args.speed
    t0 = time.monotonic()
    n = replay(session, records, speed=speed, keys=args.keys, stop=stop, progress=args.progress)
    session.close()
    dt = time.monotonic() - t0
    print(json.dumps({"replayed": n, "seconds": round(dt, 3), "msg_per_s": round(n / dt, 1) if dt else None}))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    stats = mcap_io.summary(args.file)
    if args.json:
        print(json.dumps(stats, indent=2))
        return 0
    print(f"{'key':<34}{'type':<16}{'count':>9}{'rate Hz':>10}{'span s':>9}{'gaps':>6}{'MB':>8}")
    for key in sorted(stats):
        s = stats[key]
        t = keys.type_for(key)
        print(f"{key:<34}{(t.__name__ if t else '?'):<16}{s['count']:>9}{s['rate_hz']:>10.2f}{s['span_s']:>9.2f}"
              f"{s['seq_gaps']:>6}{s['bytes'] / 1e6:>8.2f}")
    total = sum(s["count"] for s in stats.values())
    print(f"{len(stats)} keys, {total} messages")
    return 0


def _listen(args: argparse.Namespace, keyexpr: str, on_sample) -> None:
    stop = threading.Event()
    install_stop_signals(stop)
    session = open_session(args, stop)
    session.declare_subscriber(keyexpr, on_sample)
    t_end = time.monotonic() + args.duration if args.duration else None
    while not stop.wait(0.1):
        if t_end and time.monotonic() >= t_end:
            break
        if getattr(args, "done", None) and args.done():
            break
    session.close()


def cmd_topics(args: argparse.Namespace) -> int:
    seen: dict[str, list[int]] = {}
    lock = threading.Lock()

    def on(sample) -> None:
        with lock:
            seen.setdefault(str(sample.key_expr), []).append(time.monotonic_ns())

    _listen(args, keys.EVERYTHING, on)
    rows = []
    for key, ts in sorted(seen.items()):
        span = (ts[-1] - ts[0]) / 1e9 if len(ts) > 1 else 0.0
        t = keys.type_for(key)
        rows.append({"key": key, "type": t.__name__ if t else "?", "count": len(ts),
                     "rate_hz": round((len(ts) - 1) / span, 2) if span > 0 else 0.0})
    if args.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            print(f"{r['key']:<36}{r['type']:<16}{r['rate_hz']:>10.2f} Hz")
        if not rows:
            print("no samples seen (is a router running and anything publishing?)", file=sys.stderr)
    return 0


def _short(v: object, n: int) -> object:
    if isinstance(v, list) and len(v) > n:
        return [_short(x, n) for x in v[:n]] + [f"... {len(v)} items"]
    if isinstance(v, list):
        return [_short(x, n) for x in v]
    return v


def cmd_echo(args: argparse.Namespace) -> int:
    count = [0]

    def on(sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = decode(key, sample.payload.to_bytes())
            out = {"key": key, "type": type(msg).__name__, **to_plain(msg)}
        except SchemaError as e:
            out = {"key": key, "error": str(e)}
        if not args.full:
            out = {k: _short(v, 8) for k, v in out.items()}
        print(json.dumps(out), flush=True)
        count[0] += 1

    args.done = lambda: args.count and count[0] >= args.count
    _listen(args, args.key, on)
    return 0


def cmd_hz(args: argparse.Namespace) -> int:
    ts: list[int] = []
    lock = threading.Lock()

    def on(_sample) -> None:
        with lock:
            ts.append(time.monotonic_ns())

    def report() -> None:
        with lock:
            window = ts[-args.window:]
        if len(window) < 2:
            print(f"{args.key}: no messages", flush=True)
            return
        dts = [(b - a) / 1e9 for a, b in itertools.pairwise(window)]
        mean = statistics.fmean(dts)
        print(f"{args.key}: rate {1 / mean:.2f} Hz  min {min(dts) * 1e3:.2f} ms  max {max(dts) * 1e3:.2f} ms  "
              f"std {statistics.pstdev(dts) * 1e3:.2f} ms  window {len(window)}", flush=True)

    last = [time.monotonic()]

    def done() -> bool:
        if time.monotonic() - last[0] >= 1.0:
            last[0] = time.monotonic()
            report()
        return False

    args.done = done
    _listen(args, args.key, on)
    report()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("keyexpr", nargs="*", help=f"key expressions (default {keys.EVERYTHING})")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--count", type=int, help="stop after this many messages")
    p.add_argument("--compression", default="lz4", choices=["none", "lz4", "zstd"])
    p.add_argument("--flush-interval", type=float, default=FLUSH_INTERVAL_S, metavar="S",
                   help="close and write a chunk at least this often: what a crash can lose (default %(default)s; "
                        "0: by size only)")
    p.add_argument("--no-fsync", action="store_true", help="do not force the chunks to the disk (at most one "
                                                           "fsync per flush interval; only a power cut needs it)")
    p.add_argument("--clock", default="wall", choices=runtime_clock.MODES,
                   help="receive times (log_time) from the host clock or the simulator's fsd/clock")
    p.add_argument("--clock-file", help="with --clock sim: the simulator's same-machine clock file ([runtime] "
                                        "clock_file)")
    p.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                   help="a field of the recording's \"fsd\" metadata (repeatable; `fsd run`: track, laps, seed, "
                        "mission, driver)")
    add_connect(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay")
    p.add_argument("file")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast)")
    g.add_argument("--fast", action="store_true", help="as fast as possible (reliable, blocking: lossless)")
    p.add_argument("--keys", nargs="+", help="only these keys")
    p.add_argument("--progress", action="store_true")
    add_connect(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("info")
    p.add_argument("file")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("topics")
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--json", action="store_true")
    add_connect(p)
    p.set_defaults(func=cmd_topics)

    p = sub.add_parser("echo")
    p.add_argument("key")
    p.add_argument("--count", type=int, help="stop after N messages")
    p.add_argument("--duration", type=float)
    p.add_argument("--full", action="store_true", help="do not shorten arrays")
    add_connect(p)
    p.set_defaults(func=cmd_echo)

    p = sub.add_parser("hz")
    p.add_argument("key")
    p.add_argument("--window", type=int, default=1000)
    p.add_argument("--duration", type=float)
    add_connect(p)
    p.set_defaults(func=cmd_hz)
