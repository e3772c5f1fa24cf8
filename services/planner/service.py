"""`fsd service planner`: the planner core on Zenoh ([services.planner]; no hardware sources)."""

from __future__ import annotations

from collections.abc import Sequence

from services.planner.core import PlannerCore, PlannerSettings
from services.runtime.carconfig import CarConfig
from services.runtime.config_section import load_section
from services.runtime.node import Source


def build(config: CarConfig) -> tuple[PlannerCore, Sequence[Source]]:
    return PlannerCore(load_section(config, "services.planner", PlannerSettings)), ()
