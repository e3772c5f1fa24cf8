"""Where the tests' real data lives: tests/data/ inside this repository (sources and licences in its README).

Every test and helper takes its fixture paths from here; nothing reads a folder outside the checkout."""

from __future__ import annotations

from pathlib import Path

TEST_DATA = Path(__file__).resolve().parent / "data"
OUSTER_DATA = TEST_DATA / "ouster"
VECTORNAV_DATA = TEST_DATA / "vectornav"
TRACKS_DATA = TEST_DATA / "tracks"
