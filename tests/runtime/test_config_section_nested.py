"""load_section's nested fields: a sub-table as a frozen dataclass, a table of numbers, a base, skipped tables."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from services.runtime import carconfig
from services.runtime.carconfig import ConfigError
from services.runtime.config_section import load_section


@dataclass(frozen=True)
class Sigmas:
    p: float = 1.0
    v: float = 5.0


@dataclass(frozen=True)
class Tuning:
    rate_hz: float = 200.0
    initial: Sigmas = field(default_factory=Sigmas)
    timeouts_s: dict[str, float] = field(default_factory=lambda: {"imu": 0.02, "gnss": 0.5})


def _load(base: Tuning | None = None, **over: object) -> Tuning:
    config = carconfig.load(overrides={f"test.tuning.{k}": v for k, v in over.items()})
    return load_section(config, "test.tuning", Tuning, base=base, skip=("noise",))


def test_a_sub_table_and_a_table_of_numbers_merge_into_the_defaults() -> None:
    t = _load(**{"initial.v": 2, "timeouts_s.gnss": 1})
    assert t == Tuning(initial=Sigmas(p=1.0, v=2.0), timeouts_s={"imu": 0.02, "gnss": 1.0})
    assert isinstance(t.initial.v, float) and isinstance(t.timeouts_s["gnss"], float)


def test_a_base_stands_in_for_the_defaults_and_a_skipped_table_is_not_read() -> None:
    base = Tuning(rate_hz=100.0, initial=Sigmas(p=0.1, v=0.2))
    assert _load(base) == base
    assert _load(base, **{"initial.p": 3.0, "noise.anything": 1}) == Tuning(100.0, Sigmas(3.0, 0.2))


@pytest.mark.parametrize(("over", "message"), [
    ({"initial.q": 1.0}, r"test\.tuning\.initial\.q: unknown key \(known: p, v\)"),
    ({"initial.p": "x"}, r"test\.tuning\.initial\.p: expected float, got str 'x'"),
    ({"initial": 1.0}, r"test\.tuning\.initial: expected a table"),
    ({"timeouts_s.imu": True}, r"test\.tuning\.timeouts_s\.imu: expected float, got bool True"),
    ({"timeouts_s": [1.0]}, r"test\.tuning\.timeouts_s: expected a table"),
])
def test_nested_errors_name_the_dotted_key(over: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        _load(**over)
