"""Loopback ports: a free one to bind (tests, `fsd run`, benchmarks, the viewer) and whether one accepts yet."""

from __future__ import annotations

import socket

HOST = "127.0.0.1"


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that is free now (TCP by default, SOCK_DGRAM for UDP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def port_open(port: int, timeout_s: float = 0.2) -> bool:
    """True when something accepts TCP connections on 127.0.0.1:port."""
    with socket.socket() as s:
        s.settimeout(timeout_s)
        return s.connect_ex((HOST, port)) == 0
