"""`fsd service control`: the control core on Zenoh ([services.control]; no hardware sources). Its commands
leave on the node's periodic tick (`ControlCore.tick_period_ns`, the [runtime] clock's time) as CanCommands,
which the gateway encodes and writes to the bus."""

from __future__ import annotations

from collections.abc import Sequence

from services.control.core import ControlCore, ControlSettings
from services.runtime.carconfig import CarConfig
from services.runtime.config_section import load_section
from services.runtime.node import Source


def build(config: CarConfig) -> tuple[ControlCore, Sequence[Source]]:
    return ControlCore(load_section(config, "services.control", ControlSettings)), ()
