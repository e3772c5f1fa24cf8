"""`fsd health NAME` (services/runtime/healthcheck.py): liveliness tokens decide the exit status."""

from __future__ import annotations

import json

import pytest

from services.runtime import healthcheck, zsession
from tests.conftest import free_port, wait_for


@pytest.fixture(autouse=True)
def _no_credentials(monkeypatch) -> None:
    monkeypatch.delenv("FSD_ZENOH_USER", raising=False)
    monkeypatch.delenv("FSD_ZENOH_PASSWORD", raising=False)


def test_names_from_tokens() -> None:
    assert healthcheck.service_of("fsd/alive/gateway") == "gateway"
    assert healthcheck.service_of("fsd/alive/a/b") is None
    assert healthcheck.service_of("fsd/health/gateway") is None
    assert healthcheck.missing(["ins", "gateway", "slam"], ["fsd/alive/gateway", "fsd/state"]) == ["ins", "slam"]


def test_exit_status_follows_the_token(router, capsys) -> None:
    session = zsession.open_client(router)
    try:
        assert healthcheck.main(["gateway", "--connect", router]) == healthcheck.MISSING
        token = session.liveliness().declare_token("fsd/alive/gateway")
        wait_for(lambda: healthcheck.main(["gateway", "--connect", router]) == healthcheck.ALIVE,
                 what="gateway healthy")
        assert healthcheck.main(["gateway", "ins", "--connect", router]) == healthcheck.MISSING
        last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert last == {"ok": False, "missing": ["ins"], "alive": ["gateway"]}
        token.undeclare()
        wait_for(lambda: healthcheck.main(["gateway", "--connect", router]) == healthcheck.MISSING,
                 what="gateway gone")
    finally:
        session.close()


def test_no_router_fails_within_the_timeout(capsys) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    assert healthcheck.main(["gateway", "--connect", ep, "--timeout", "0.5"]) == healthcheck.NO_SESSION
    assert json.loads(capsys.readouterr().out)["ok"] is False
