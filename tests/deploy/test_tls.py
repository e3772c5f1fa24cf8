"""TLS option: deploy/certs/make_test_certs.sh material on the car's router, over loopback."""

from __future__ import annotations

import shutil
import stat
import subprocess

import pytest
import zenoh

from tests.deploy.helpers import DEPLOY, router_process, try_open

pytestmark = pytest.mark.skipif(not (shutil.which("openssl") and shutil.which("bash")),
                                reason="needs bash and openssl to make the test certificates")


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", str(DEPLOY / "certs" / "make_test_certs.sh"), str(out), "dcu.local", "10.0.0.2"],
                   check=True, capture_output=True)
    return out


def test_certificates_chain_to_the_ca_and_name_the_router(certs) -> None:
    for name in ("router", "client"):
        out = subprocess.run(["openssl", "verify", "-CAfile", str(certs / "ca.pem"), str(certs / f"{name}.pem")],
                             capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
    text = subprocess.run(["openssl", "x509", "-in", str(certs / "router.pem"), "-noout", "-ext", "subjectAltName"],
                          capture_output=True, text=True, check=True).stdout
    for san in ("DNS:localhost", "IP Address:127.0.0.1", "DNS:dcu.local", "IP Address:10.0.0.2"):
        assert san in text
    for key in certs.glob("*-key.pem"):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key


def test_tls_router_accepts_a_client_that_trusts_the_ca_only(certs, tmp_path) -> None:
    tls = {
        "transport/link/tls/listen_certificate": str(certs / "router.pem"),
        "transport/link/tls/listen_private_key": str(certs / "router-key.pem"),
    }
    with router_process(tmp_path, scheme="tls", **tls) as (ep, passwords):
        trusting = {"transport/link/tls/root_ca_certificate": str(certs / "ca.pem")}
        try_open(ep, "laptop", passwords["laptop"], timeout_s=10.0, **trusting).close()
        with pytest.raises(zenoh.ZError):
            try_open(ep, "laptop", passwords["laptop"])
        with pytest.raises(zenoh.ZError):
            try_open(ep, "laptop", "wrong", **trusting)
