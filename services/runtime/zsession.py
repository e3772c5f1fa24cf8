"""Zenoh sessions with safe defaults: multicast scouting off, explicit loopback endpoints only by default.

The endpoint comes from (first wins) the argument, the environment variable FSD_ZENOH_CONNECT (comma-separated,
set by `fsd up` for its children), the car config's [zenoh] section, or tcp/127.0.0.1:7447.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import threading
import time
from collections.abc import Sequence

import zenoh

from services.common.errors import ConnectError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENV_CONNECT = "FSD_ZENOH_CONNECT"
ENV_USER = "FSD_ZENOH_USER"
ENV_PASSWORD = "FSD_ZENOH_PASSWORD"
ENV_TLS_CA = "FSD_ZENOH_TLS_CA"  # the CA certificate (PEM) a client checks a tls/ router's certificate against
CLI_TIMEOUT_S = 3.0  # a command-line verb's connect timeout: it fails in one line instead of waiting for ever
# batches (64 KB each) per priority queue of every link (zenoh's default: 2; at most 16; allocated lazily)
ROUTER_QUEUE = {"control": 2, "real_time": 4, "interactive_high": 8, "interactive_low": 8, "data_high": 16,
                "data": 16, "data_low": 16, "background": 4}
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
_ZENOH_TIMEOUT = "Timeout!"  # what zenoh.open's error says when no endpoint gave a session in time


def endpoints(connect: str | Sequence[str] | None = None) -> list[str]:
    if connect:
        eps = [connect] if isinstance(connect, str) else list(connect)
    elif os.environ.get(ENV_CONNECT):
        eps = [e.strip() for e in os.environ[ENV_CONNECT].split(",") if e.strip()]
    else:
        eps = [DEFAULT_ENDPOINT]
    return [e if "/" in e else f"tcp/{e}" for e in eps]


def add_login_args(p: argparse.ArgumentParser) -> None:
    """--user, --password, --tls-ca of a client verb (`fsd view`, `fsd foxglove`): make_config's defaults."""
    p.add_argument("--user", help=f"Zenoh user (default ${ENV_USER})")
    p.add_argument("--password", help=f"Zenoh password (default ${ENV_PASSWORD})")
    p.add_argument("--tls-ca", metavar="CA.pem",
                   help=f"for a tls/ endpoint: the CA certificate of the car's router (default ${ENV_TLS_CA})")


def make_config(
    mode: str = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    user: str | None = None,
    password: str | None = None,
    config_file: str | None = None,
    tls_ca: str | None = None,
) -> zenoh.Config:
    """A zenoh.Config with scouting disabled. A config_file (json5, e.g. the router's ACL) is loaded first.
    tls_ca (default $FSD_ZENOH_TLS_CA): the CA certificate a client checks a tls/ endpoint's router against (the
    laptop's; without it zenoh trusts Mozilla's roots only, which a car's own CA is not among)."""
    cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode == "client" and connect:
        # Keep trying the router rather than giving up at start (supervised services may start first).
        cfg.insert_json5("connect/timeout_ms", "-1")
        # and, once connected, back within about a second of the router's return (a laptop whose link came
        # back, a restarted router): zenoh's default backs off to 4 s between tries
        cfg.insert_json5("connect/retry", json.dumps(RECONNECT))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif mode != "router":
        cfg.insert_json5("listen/endpoints", "[]")
    user = user or os.environ.get(ENV_USER)
    password = password or os.environ.get(ENV_PASSWORD)
    tls_ca = tls_ca or os.environ.get(ENV_TLS_CA)
    if tls_ca:
        cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls_ca)))
    if user and password:
        cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return cfg


def open_client(connect: str | Sequence[str] | None = None, timeout_s: float | None = None,
                stop: threading.Event | None = None, **kw: object) -> zenoh.Session:
    """A client session. timeout_s None (the services'): keep trying until a router answers, since a supervised
    service may start before its router. A number (the command-line verbs', CLI_TIMEOUT_S): give up after that
    long with a ConnectError that names the endpoint and why (nothing listens there, or the router refused the
    session: user or password). Either way `stop` set meanwhile (by a SIGINT/SIGTERM handler) raises
    KeyboardInterrupt at once: zenoh.open blocks its thread, where no Python signal handler runs, so it runs
    in a helper thread while this one waits."""
    eps = endpoints(connect)
    cfg = make_config("client", connect=eps, **kw)  # type: ignore[arg-type]
    if timeout_s is not None:
        cfg.insert_json5("connect/timeout_ms", json.dumps(max(1, int(timeout_s * 1000))))
    done = threading.Event()
    result: list[zenoh.Session | BaseException] = []

    def opener() -> None:
        try:
            result.append(zenoh.open(cfg))
        except BaseException as e:  # handed to the waiting thread
            result.append(e)
        finally:
            done.set()

    threading.Thread(target=opener, name="zenoh-open", daemon=True).start()
    # zenoh gives up by itself after timeout_s; the margin only guards against it not doing so
    deadline = None if timeout_s is None else time.monotonic() + timeout_s + 5.0
    while not done.wait(0.05):
        if stop is not None and stop.is_set():
            raise KeyboardInterrupt
        if deadline is not None and time.monotonic() > deadline:
            raise ConnectError(f"no Zenoh session with {', '.join(eps)} after {timeout_s:g} s: {_why(eps)}")
    out = result[0]
    if isinstance(out, zenoh.ZError):
        if _ZENOH_TIMEOUT in str(out):
            raise ConnectError(f"no Zenoh session with {', '.join(eps)} after {timeout_s:g} s: {_why(eps)}") from None
        raise ConnectError(f"no Zenoh session with {', '.join(eps)}: {_zenoh_message(out)}") from None
    if isinstance(out, BaseException):
        raise out
    return out


def _why(eps: Sequence[str]) -> str:
    """Why no session came up, from a plain TCP connect to each endpoint: zenoh reports a refused handshake
    (wrong user or password) exactly as an unreachable router (connect timeout)."""
    reasons = []
    for ep in eps:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.split("#", 1)[0].rpartition(":")
        if proto not in ("tcp", "tls") or not port.isdigit():
            reasons.append(f"{ep}: no answer")
            continue
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
                pass
        except ConnectionRefusedError:
            reasons.append(f"nothing listens on {ep} (is the router running?)")
        except OSError as e:
            reasons.append(f"{ep} unreachable ({e.strerror or type(e).__name__})")
        else:
            reasons.append(f"the router on {ep} refused the session (user or password wrong or missing: "
                           f"${ENV_USER} / ${ENV_PASSWORD}" + ("; or the TLS settings" if proto == "tls" else "") + ")")
    return "; ".join(reasons)


def _zenoh_message(e: BaseException) -> str:
    """A ZError's text without the Rust source location zenoh appends."""
    return re.sub(r"\s+at /\S+\.rs:\d+\.?\s*$", "", " ".join(str(e).split()))


def open_router(listen: str | Sequence[str] = DEFAULT_ENDPOINT, config_file: str | None = None) -> zenoh.Session:
    """A router. Without a config file (`fsd run`, `fsd up`): the transmission queues of
    deploy/zenoh/router.json5 (ROUTER_QUEUE), so that a consumer that falls behind for a moment (a starved
    recorder) is buffered before blocking congestion control holds back its publishers."""
    eps = [listen] if isinstance(listen, str) else list(listen)
    cfg = make_config("router", listen=eps, config_file=config_file)
    if config_file is None:
        cfg.insert_json5("transport/link/tx/queue/size", json.dumps(ROUTER_QUEUE))
    return zenoh.open(cfg)
