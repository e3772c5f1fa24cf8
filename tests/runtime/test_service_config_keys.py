"""Every service's [services.<name>] section: a typo'd key or a wrong type is an InputError (the CLI's one-line
error, exit 2) that names the dotted key, raised while the service is built, before it opens anything."""

from __future__ import annotations

import importlib

import pytest

from services.common.errors import InputError
from services.runtime import carconfig

CASES = [
    ("gateway", "services.gateway.bogus", 1),
    ("gateway", "services.gateway.latency_ms", "abc"),
    ("ins", "services.ins.bogus", 1),
    ("ins", "services.ins.origin_lla_deg", [91.0, 8.0, 100.0]),
    ("lidar", "services.lidar.bogus", 1),
    ("lidar", "services.lidar.max_range_m", "abc"),
    ("lidar", "services.lidar.ground.bogus", 1),
    ("lidar", "services.lidar.odometry.voxel_m", "coarse"),
    ("estimator", "services.estimator.bogus", 1),
    ("estimator", "services.estimator.output_rate_hz", "x"),
    ("slam", "services.slam.bogus", 1),
    ("slam", "services.slam.max_range_m", "abc"),
    ("planner", "services.planner.bogus", 1),
    ("planner", "services.planner.laps", "ten"),
    ("control", "services.control.bogus", 1),
    ("control", "services.control.period_s", "fast"),
    ("control", "services.control.watchdog.state_timeout_s", "soon"),
    ("control", "services.control.car.bogus", 1),
]


@pytest.mark.parametrize(("service", "key", "value"), CASES, ids=[f"{k}={v!r}" for _, k, v in CASES])
def test_a_bad_key_is_an_input_error_naming_it(service: str, key: str, value: object) -> None:
    config = carconfig.load(None, {key: value})
    build = importlib.import_module(f"services.{service}.service").build
    with pytest.raises(InputError) as err:
        build(config)
    assert key in str(err.value) and "\n" not in str(err.value)


def test_the_default_config_builds_every_service_without_a_key_error() -> None:
    config = carconfig.load(None)
    # no device opened at build (the sources run in the node)
    for service in ("lidar", "slam", "estimator", "planner", "control"):
        core, _ = importlib.import_module(f"services.{service}.service").build(config)
        assert core.name == service
