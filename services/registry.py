"""The services `fsd up` / `fsd service NAME` / `fsd process NAME` know, and how each is built.

Each entry names a builder ``module:function`` taking the CarConfig and returning ``(core, sources)``: the pure
core and the hardware readers its node shell runs (empty for algorithm services). Imports are lazy, so one
service's dependencies never slow another's start.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence

from services.runtime.carconfig import CarConfig
from services.runtime.core import ServiceCore
from services.runtime.node import Source

BUILDERS: dict[str, str] = {
    "heartbeat": "services.heartbeat:build",
    "sim": "services.sim.service:build",
    "gateway": "services.gateway.service:build",
    "ins": "services.ins.service:build",
    "lidar": "services.lidar.service:build",
    "estimator": "services.estimator.service:build",
    "slam": "services.slam.service:build",
    "planner": "services.planner.service:build",
    "control": "services.control.service:build",
}

# Services `fsd up` starts when none are named, in start order.
DEFAULT_UP: tuple[str, ...] = ("gateway", "ins", "lidar", "estimator", "slam")


def names() -> list[str]:
    return sorted(BUILDERS)


def build(name: str, config: CarConfig) -> tuple[ServiceCore, Sequence[Source]]:
    try:
        target = BUILDERS[name]
    except KeyError:
        raise KeyError(f"unknown service {name!r}; known: {', '.join(names())}") from None
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)(config)
