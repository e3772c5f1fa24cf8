"""Fixtures for the deployment tests: the car's router config running on loopback."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import zenoh

from tests.deploy.helpers import router_process, try_open


@pytest.fixture(scope="session")
def car_router(tmp_path_factory) -> Iterator[tuple[str, dict[str, str]]]:
    """deploy/zenoh/router.json5 on a free loopback port: (endpoint, {user: password})."""
    with router_process(tmp_path_factory.mktemp("acl")) as r:
        yield r


@pytest.fixture
def login(car_router):
    """login(user) -> a session of that user on the car's router, closed after the test."""
    ep, passwords = car_router
    sessions: list[zenoh.Session] = []

    def open_as(user: str) -> zenoh.Session:
        sessions.append(try_open(ep, user, passwords[user], timeout_s=10.0))
        return sessions[-1]

    yield open_as
    for s in sessions:
        s.close()
