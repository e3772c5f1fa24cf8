"""Helpers for the deployment tests: the car's router config with test overrides, sessions, an inbox."""

from __future__ import annotations

import json
import secrets
import subprocess
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import zenoh

from services.runtime import zsession
from tests.conftest import PY, ROOT, free_port, port_open, spawn, stop, wait_for

DEPLOY = ROOT / "deploy"
ROUTER_CONFIG = DEPLOY / "zenoh" / "router.json5"
# Users the car's dictionary holds (deploy/zenoh/make_credentials.sh): one per service, and the laptop.
USERS = ("gateway", "ins", "lidar", "estimator", "slam", "planner", "control", "sim", "recorder", "laptop")


def router_config(**overrides: object) -> dict:
    """deploy/zenoh/router.json5 as zenoh 1.10 parses it (every field, defaults filled in), with overrides
    given as slash paths, e.g. {"listen/endpoints": [...]}."""
    cfg = zenoh.Config.from_file(str(ROUTER_CONFIG))
    for path, value in overrides.items():
        cfg.insert_json5(path, json.dumps(value))
    return json.loads(str(cfg))


def acl_rules(cfg: dict) -> dict[str, dict]:
    return {r["id"]: r for r in cfg["access_control"]["rules"]}


def write_users(path: Path, users: tuple[str, ...] = USERS) -> dict[str, str]:
    passwords = {u: secrets.token_hex(12) for u in users}
    path.write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    return passwords


@contextmanager
def router_process(tmp: Path, acl: bool = True, scheme: str = "tcp",
                   **overrides: object) -> Iterator[tuple[str, dict[str, str]]]:
    """The car's router (deploy/zenoh/router.json5) on a free loopback port with a fresh dictionary.
    acl=False switches the access-control list off (the control case: same auth, no filtering); overrides
    are further config paths and values, passed as **{"transport/link/tls/...": value}."""
    port = free_port()
    ep = f"{scheme}/127.0.0.1:{port}"
    passwords = write_users(tmp / "users.txt")
    cfg = router_config(**{
        "listen/endpoints": [ep],
        "transport/auth/usrpwd/dictionary_file": str(tmp / "users.txt"),
        "access_control/enabled": acl,
        **overrides,
    })
    path = tmp / ("router.json5" if acl else "router-no-acl.json5")
    path.write_text(json.dumps(cfg))
    proc = spawn([PY, "-m", "services.runtime.router", "--listen", ep, "--config", str(path)],
                 stdout=subprocess.DEVNULL)
    try:
        wait_for(lambda: port_open(port) or proc.poll() is not None, what="router port")
        assert proc.poll() is None, f"router exited with {proc.returncode}"
        yield ep, passwords
    finally:
        stop(proc)


def try_open(ep: str, user: str | None, password: str | None, timeout_s: float = 1.5,
             **overrides: object) -> zenoh.Session:
    """A client session that gives up after timeout_s (raises zenoh.ZError) instead of retrying forever."""
    cfg = zsession.make_config("client", connect=[ep], user=user, password=password)
    cfg.insert_json5("connect/timeout_ms", json.dumps(int(timeout_s * 1000)))
    for path, value in overrides.items():
        cfg.insert_json5(path, json.dumps(value))
    return zenoh.open(cfg)


class Inbox:
    """Every (key, payload) a subscriber received, for waiting on conditions."""

    def __init__(self, session: zenoh.Session, keyexpr: str = "fsd/**") -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []
        self._sub = session.declare_subscriber(keyexpr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def has(self, key: str, payload: bytes) -> bool:
        with self._lock:
            return (key, payload) in self.items

    def payloads(self) -> set[bytes]:
        with self._lock:
            return {p for _, p in self.items}


def put(session: zenoh.Session, key: str, payload: bytes) -> None:
    """Reliable, blocking put: nothing is dropped for congestion, so absence means the router filtered it."""
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def put_until_seen(sender: zenoh.Session | zenoh.Publisher, key: str, inbox: Inbox, what: str) -> None:
    """Publish on key (through a session, or a publisher declared on key) until inbox has one of those puts:
    the route from publisher to subscriber then exists."""
    sent: set[bytes] = set()

    def arrived() -> bool:
        payload = f"warm {key} {len(sent)}".encode()
        sent.add(payload)
        if isinstance(sender, zenoh.Publisher):
            sender.put(payload)
        else:
            put(sender, key, payload)
        return bool(sent & inbox.payloads())

    wait_for(arrived, timeout=15.0, what=what, poll=0.05)
