"""Two hosts: the car (its router and a service) in one network namespace, the laptop in another, joined by a
veth pair whose addresses (10.199.N.1 and .2) exist only inside those namespaces. The laptop connects with
user/password and TLS (deploy/certs/make_test_certs.sh material) to the car's address; the car's own TCP port
is bound to its loopback, so from the laptop's namespace nothing but the router's TLS port answers. The test
creates the namespaces and removes them whatever happens; it skips where they cannot be created."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator

import pytest

from tests.conftest import ROOT, free_port
from tests.deploy.helpers import DEPLOY, router_config, write_users

IP = shutil.which("ip")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run([IP or "ip", *args], capture_output=True, text=True, check=check, timeout=10)


def _why_not() -> str | None:
    if not IP:
        return "needs the ip command (iproute2)"
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if not (shutil.which("openssl") and shutil.which("bash")):
        return "needs bash and openssl to make the test certificates"
    probe = f"fsdprobe{os.getpid() % 100000}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"cannot create a network namespace here: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


pytestmark = pytest.mark.skipif(bool(_why_not()), reason=_why_not() or "")


class Hosts:
    """The two namespaces and the veth pair between them."""

    def __init__(self) -> None:
        n = os.getpid() % 200 + 1
        self.car, self.lap = f"fsdcar{n}", f"fsdlap{n}"
        self.car_if, self.lap_if = f"fsdc{n}", f"fsdl{n}"
        self.car_ip, self.lap_ip = f"10.199.{n}.1", f"10.199.{n}.2"

    def up(self) -> None:
        _ip("netns", "add", self.car)
        _ip("netns", "add", self.lap)
        _ip("link", "add", self.car_if, "type", "veth", "peer", "name", self.lap_if)
        for ns, dev, addr in ((self.car, self.car_if, self.car_ip), (self.lap, self.lap_if, self.lap_ip)):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def down(self) -> None:
        for ns in (self.car, self.lap):  # deleting a namespace deletes its end of the veth pair, and so the pair
            _ip("netns", "del", ns, check=False)
        _ip("link", "del", self.car_if, check=False)

    def spawn(self, ns: str, *args: str, **kw) -> subprocess.Popen:
        return subprocess.Popen([IP or "ip", "netns", "exec", ns, sys.executable, *args], cwd=ROOT,
                                start_new_session=True, **kw)

    def run(self, ns: str, *args: str, timeout: float = 40.0) -> subprocess.CompletedProcess:
        return subprocess.run([IP or "ip", "netns", "exec", ns, sys.executable, *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    h = Hosts()
    try:
        h.up()
        yield h
    finally:
        h.down()


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, 15)
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, 9)
            p.wait()


def _probe(hosts: Hosts, ns: str, host: str, port: int) -> str:
    code = ("import socket,sys\ntry:\n socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=1.0)\n"
            " print('open')\nexcept OSError as e:\n print(type(e).__name__)")
    return hosts.run(ns, "-c", code, host, str(port), timeout=10.0).stdout.strip()


def test_the_laptop_reaches_the_cars_router_over_tls_with_a_password_and_nothing_else(hosts, tmp_path) -> None:
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(DEPLOY / "certs" / "make_test_certs.sh"), str(certs), hosts.car_ip],
                   check=True, capture_output=True)
    passwords = write_users(tmp_path / "users.txt")
    car_port, tls_port = free_port(), free_port()
    car_ep, tls_ep = f"tcp/127.0.0.1:{car_port}", f"tls/{hosts.car_ip}:{tls_port}"
    cfg = router_config(**{
        "transport/auth/usrpwd/dictionary_file": str(tmp_path / "users.txt"),
        "transport/link/tls/listen_certificate": str(certs / "router.pem"),
        "transport/link/tls/listen_private_key": str(certs / "router-key.pem"),
    })
    (tmp_path / "router.json5").write_text(json.dumps(cfg))
    router = hosts.spawn(hosts.car, "-m", "services.runtime.router", "--listen", car_ep, "--listen",
                         f"{tls_ep}#so_sndbuf=65536", "--config", str(tmp_path / "router.json5"),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    car = None
    try:
        car = hosts.spawn(hosts.car, "-m", "tests.laptop.roles", "car", car_ep, passwords["estimator"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        got = hosts.run(hosts.lap, "-m", "tests.laptop.roles", "laptop", tls_ep, passwords["laptop"],
                        str(certs / "ca.pem"), "20")
        assert got.returncode == 0, (got.stdout, got.stderr[-2000:])
        assert json.loads(got.stdout.splitlines()[-1])["states"] >= 20
        wrong = hosts.run(hosts.lap, "-m", "tests.laptop.roles", "laptop", tls_ep, "not-the-password",
                          str(certs / "ca.pem"), "1")
        assert wrong.returncode != 0  # refused at session open
        # from the laptop: the router's TLS port answers; the car's own TCP port (on the car's loopback) and
        # anything on the laptop's loopback do not; and the car's loopback is not the laptop's
        assert _probe(hosts, hosts.lap, hosts.car_ip, tls_port) == "open"
        assert _probe(hosts, hosts.lap, hosts.car_ip, car_port) == "ConnectionRefusedError"
        assert _probe(hosts, hosts.lap, "127.0.0.1", car_port) == "ConnectionRefusedError"
        assert _probe(hosts, hosts.car, "127.0.0.1", car_port) == "open"
        # the veth addresses exist only inside the namespaces (nothing is sent to them from this host's)
        here = _ip("addr", "show").stdout
        assert hosts.car_ip not in here and hosts.lap_ip not in here
        assert hosts.car_ip in _ip("-n", hosts.car, "addr", "show").stdout
    finally:
        if car is not None:
            _stop(car)
        _stop(router)


def test_the_fixture_leaves_no_namespace_behind() -> None:
    h = Hosts()
    try:
        h.up()
    finally:
        h.down()
    names = _ip("netns", "list").stdout
    assert h.car not in names and h.lap not in names
    assert h.car_if not in _ip("link", "show").stdout
