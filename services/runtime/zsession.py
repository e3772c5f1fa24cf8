"""Zenoh sessions with safe defaults: multicast scouting off, explicit loopback endpoints only by default.

The endpoint comes from (first wins) the argument, the environment variable FSD_ZENOH_CONNECT (comma-separated,
set by `fsd up` for its children), the car config's [zenoh] section, or tcp/127.0.0.1:7447.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENV_CONNECT = "FSD_ZENOH_CONNECT"
ENV_USER = "FSD_ZENOH_USER"
ENV_PASSWORD = "FSD_ZENOH_PASSWORD"


def endpoints(connect: str | Sequence[str] | None = None) -> list[str]:
    if connect:
        eps = [connect] if isinstance(connect, str) else list(connect)
    elif os.environ.get(ENV_CONNECT):
        eps = [e.strip() for e in os.environ[ENV_CONNECT].split(",") if e.strip()]
    else:
        eps = [DEFAULT_ENDPOINT]
    return [e if "/" in e else f"tcp/{e}" for e in eps]


def make_config(
    mode: str = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    user: str | None = None,
    password: str | None = None,
    config_file: str | None = None,
) -> zenoh.Config:
    """A zenoh.Config with scouting disabled. A config_file (json5, e.g. the router's ACL) is loaded first."""
    cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode == "client" and connect:
        # Keep trying the router rather than giving up at start (supervised services may start first).
        cfg.insert_json5("connect/timeout_ms", "-1")
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif mode != "router":
        cfg.insert_json5("listen/endpoints", "[]")
    user = user or os.environ.get(ENV_USER)
    password = password or os.environ.get(ENV_PASSWORD)
    if user and password:
        cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return cfg


def open_client(connect: str | Sequence[str] | None = None, **kw: object) -> zenoh.Session:
    return zenoh.open(make_config("client", connect=endpoints(connect), **kw))  # type: ignore[arg-type]


def open_router(listen: str | Sequence[str] = DEFAULT_ENDPOINT, config_file: str | None = None) -> zenoh.Session:
    eps = [listen] if isinstance(listen, str) else list(listen)
    return zenoh.open(make_config("router", listen=eps, config_file=config_file))
