"""The simulated recording the pipeline tests share (built once per session: it takes ~30 s on 2 cores)."""

from __future__ import annotations

import argparse

import pytest

from services.pipeline import cli
from services.pipeline.offline import run_pipeline
from services.runtime import carconfig
from services.sim.cli import load_track
from services.sim.engine import SimEngine, to_records

SIM_S = 9.0


@pytest.fixture(scope="session")
def config():
    return carconfig.load()


@pytest.fixture(scope="session")
def raw(config):
    """9 s of autocross with LiDAR, as `fsd sim -o` records it: raw streams and truth only."""
    return list(to_records(SimEngine(config, load_track("autocross"), seed=4, lidar=True, t_max_s=SIM_S)))


@pytest.fixture(scope="session")
def completion(raw, config):
    return run_pipeline(raw, config)


def eval_cli(argv: list[str]) -> int:
    """`fsd eval ARGV` in-process (its exit code), through the verb's own argument parser."""
    ap = argparse.ArgumentParser()
    cli.register(ap.add_subparsers())
    args = ap.parse_args(["eval", *argv])
    return args.func(args)
