"""deploy/docker-compose.yml: docker-compose accepts it with both switch settings (env/car.env, env/sim.env),
and its services are the `fsd service` names, users and ACL subjects of the rest of the project.

Docker cannot run here, so this checks what `docker compose config` / `docker-compose config` resolves.
The structural checks read that output with PyYAML (skipped without it).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tomllib
from functools import cache
from pathlib import Path

import pytest

from services import registry
from tests.deploy.helpers import DEPLOY, USERS, router_config

COMPOSE_FILE = DEPLOY / "docker-compose.yml"
SOURCES = ("car", "sim")
# The services the car runs, each an `fsd service NAME` container with its own Zenoh user of the same name.
DEPLOYED = ("gateway", "ins", "lidar", "estimator", "slam", "planner", "control", "sim")
NOT_DEPLOYED = {"heartbeat"}  # the foundation's demo service
OTHERS = ("router", "recorder")
HOST_NETWORK = ("gateway", "ins", "lidar")


@cache
def compose_command() -> tuple[str, ...] | None:
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True)
        if probe.returncode == 0:
            return ("docker", "compose")
    return ("docker-compose",) if shutil.which("docker-compose") else None


def env_file(source: str) -> dict[str, str]:
    pairs = (line.split("=", 1) for line in (DEPLOY / "env" / f"{source}.env").read_text().splitlines()
             if line.strip() and not line.startswith("#"))
    return {k.strip(): v.strip() for k, v in pairs}


@pytest.fixture(scope="module")
def secrets_dir(tmp_path_factory) -> Path:
    if not (shutil.which("bash") and shutil.which("openssl")):
        pytest.skip("needs bash and openssl for deploy/zenoh/make_credentials.sh")
    out = tmp_path_factory.mktemp("secrets")
    subprocess.run(["bash", str(DEPLOY / "zenoh" / "make_credentials.sh"), str(out)], check=True,
                   capture_output=True)
    return out


def compose(source: str, secrets: Path, *args: str) -> str:
    cmd = compose_command()
    if cmd is None:
        pytest.skip("no `docker compose` or `docker-compose` binary (CI: apt-get install docker-compose)")
    # Only what compose needs from this shell, so a developer's own FSD_* variables cannot leak in.
    env = {k: v for k, v in os.environ.items() if k in ("PATH", "HOME", "DOCKER_CONFIG", "DOCKER_HOST")}
    env["FSD_SECRETS_DIR"] = str(secrets)
    out = subprocess.run([*cmd, "--env-file", str(DEPLOY / "env" / f"{source}.env"), "-f", str(COMPOSE_FILE),
                          *args], capture_output=True, text=True, env=env, cwd=DEPLOY)
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.fixture(scope="module", params=SOURCES)
def resolved(request, secrets_dir) -> tuple[str, dict]:
    yaml = pytest.importorskip("yaml", reason="PyYAML reads the resolved compose file")
    return request.param, yaml.safe_load(compose(request.param, secrets_dir, "config"))["services"]


def fsd_services(services: dict) -> dict[str, dict]:
    return {k: v for k, v in services.items() if k not in OTHERS}


@pytest.mark.parametrize("source", SOURCES)
def test_compose_accepts_both_switch_settings(source, secrets_dir) -> None:
    names = set(compose(source, secrets_dir, "config", "--services").split())
    base = set(DEPLOYED) - {"sim"} | set(OTHERS)
    assert base <= names <= base | {"sim"}
    assert source == "car" or "sim" in names


@pytest.mark.parametrize("source", SOURCES)
def test_the_switch_is_consistent(source) -> None:
    env = env_file(source)
    assert env["FSD_SOURCE"] == source
    assert env["COMPOSE_PROFILES"] == ("sim" if source == "sim" else "")
    overrides = json.loads(env["FSD_CONFIG_OVERRIDES"] or "{}")
    car = tomllib.loads((DEPLOY / "car.toml").read_text())
    for dotted in overrides:  # each override names a key the car config has
        node = car
        for part in dotted.split("."):
            assert isinstance(node, dict) and part in node, f"{source}.env: no {dotted} in car.toml"
            node = node[part]


@pytest.mark.parametrize("name", DEPLOYED)
def test_each_deployed_service_is_an_fsd_service(name) -> None:
    if name not in registry.BUILDERS:
        pytest.skip(f"`fsd service {name}` is not in services/registry.py BUILDERS yet")
    assert name in registry.names()


def test_every_registered_service_is_deployed_as_under_fsd_up() -> None:
    assert set(registry.BUILDERS) - NOT_DEPLOYED <= set(DEPLOYED)
    assert set(registry.DEFAULT_UP) - NOT_DEPLOYED <= set(DEPLOYED)


def test_services_run_fsd_with_their_own_user_and_health_check(resolved) -> None:
    _, services = resolved
    acl_users = {u for s in router_config()["access_control"]["subjects"] for u in s.get("usernames") or []}
    passwords = set()
    for name, svc in services.items():
        assert svc.get("restart") == ("on-failure" if name == "sim" else "unless-stopped"), name
    for name, svc in fsd_services(services).items():
        assert svc["command"] == ["service", name]
        assert svc["environment"]["FSD_ZENOH_USER"] == name
        assert name in acl_users and name in USERS
        passwords.add(svc["environment"]["FSD_ZENOH_PASSWORD"])
        assert svc["healthcheck"]["test"][-1] == name
        assert svc["network_mode"] == "host"
    assert len(passwords) == len(fsd_services(services))
    rec = services["recorder"]
    assert rec["environment"]["FSD_ZENOH_USER"] == "recorder"
    assert "fsd record -o /data/run-" in rec["entrypoint"][-1]
    assert any(v["target"] == "/data" and v["type"] == "volume" for v in _volumes(rec))


def test_hardware_access_and_the_car_config(resolved) -> None:
    source, services = resolved
    device = services["ins"]["devices"][0]
    if isinstance(device, dict):  # docker compose v2 prints the long form
        device = f"{device['source']}:{device['target']}"
    assert device == ("/dev/null" if source == "sim" else "/dev/ttyUSB0") + ":/dev/vn300"
    for name in HOST_NETWORK:
        assert services[name]["network_mode"] == "host"
    for name, svc in fsd_services(services).items():
        cfg = [v for v in _volumes(svc) if v["target"] == "/etc/fsd/car.toml"]
        assert cfg and cfg[0]["read_only"] is True, name
        assert svc["environment"]["FSD_CAR_CONFIG"] == "/etc/fsd/car.toml"
    assert [n for n, s in services.items() if s.get("profiles")] == ["sim"]
    assert services["sim"]["profiles"] == ["sim"]
    router = services["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert any(v["target"] == "/etc/zenoh/router.json5" and v["read_only"] for v in _volumes(router))


def _volumes(svc: dict) -> list[dict]:
    """Volumes in the long form (docker-compose v1 prints the short "src:dst:ro" form)."""
    out = []
    for v in svc.get("volumes", []):
        if isinstance(v, str):
            parts = v.split(":")
            kind = "bind" if parts[0].startswith(("/", ".")) else "volume"
            out.append({"source": parts[0], "target": parts[1], "read_only": parts[2:] == ["ro"], "type": kind})
        else:
            out.append({"read_only": False, **v})
    return out


def test_the_image_copies_what_exists_and_runs_as_a_user() -> None:
    lines = [ln.split() for ln in (DEPLOY / "Dockerfile").read_text().splitlines() if ln and ln[0].isupper()]
    assert lines[0] == ["FROM", "python:3.11-slim"]
    for words in (w for w in lines if w[0] == "COPY"):
        for src in words[1:-1]:
            assert (DEPLOY.parent / src).exists(), f"Dockerfile copies missing {src}"
            assert f"!{src.rstrip('/')}" in (DEPLOY / "Dockerfile.dockerignore").read_text(), src
    users = [w[1] for w in lines if w[0] == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert [w for w in lines if w[0] == "ENTRYPOINT"] == [["ENTRYPOINT", '["fsd"]']]
