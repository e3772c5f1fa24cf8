"""Fixtures for the VN-300 protocol tests: the real VN-100 capture F00294 and its reference CSV."""

from __future__ import annotations

import pytest

from tests.data_paths import VECTORNAV_DATA


@pytest.fixture(scope="session")
def f00294() -> bytes:
    return (VECTORNAV_DATA / "F00294").read_bytes()


@pytest.fixture(scope="session")
def f00294_csv() -> tuple[list[str], list[list[str]]]:
    """Header names and rows of printed values (strings, to keep their printed precision)."""
    lines = (VECTORNAV_DATA / "F00294_B").read_text().splitlines()
    split = [[c.strip() for c in line.split(",") if c.strip()] for line in lines if line.strip()]
    return split[0], split[1:]
