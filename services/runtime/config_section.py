"""One section of the car config as a frozen dataclass: defaults on the dataclass only, unknown keys and wrong
types an error naming the dotted key.

    @dataclass(frozen=True, slots=True)
    class Figures:
        enabled: bool = True
        scale_std: float = 0.002

    figures = load_section(config, "sim.errors", Figures)

Field types are the annotations (evaluated, so `from __future__ import annotations` is fine): bool, int,
float (an int is accepted), str, tuples of those (a TOML array), `dict[str, float]` (a table of numbers, its
entries over the default's) and a nested dataclass (a sub-table, loaded the same way, its fields over the
default's). A missing section gives the defaults. `base`: an instance whose values stand in for the dataclass
defaults (values the caller derives from elsewhere in the config); `skip`: sub-tables the caller reads itself.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Iterable
from typing import Any, TypeVar

from services.runtime.carconfig import CarConfig, ConfigError, _coerce

T = TypeVar("T")


def load_section(config: CarConfig, key: str, cls: type[T], base: T | None = None,
                 skip: Iterable[str] = ()) -> T:
    """`cls(**[key])` with each value checked against the field's type (ConfigError names `key.field`)."""
    table = {k: v for k, v in config.section(key).items() if k not in set(skip)}
    return _build(key, table, cls, base)


def _build(key: str, table: dict[str, Any], cls: Any, base: Any) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    _check_known(key, table, fields)
    old = (lambda name: getattr(base, name)) if base is not None else (lambda name: _default(fields[name]))
    values = {name: _check(f"{key}.{name}", v, hints[name], lambda n=name: old(n)) for name, v in table.items()}
    try:
        return dataclasses.replace(base, **values) if base is not None else cls(**values)
    except ValueError as e:  # a __post_init__ range check
        raise ConfigError(key, str(e)) from None


def check_keys(config: CarConfig, key: str, known: Iterable[str]) -> None:
    """ConfigError naming the first key of section `key` that is not in `known` (a typo must not be ignored)."""
    _check_known(key, config.section(key), known)


def _check_known(key: str, table: dict[str, Any], known: Iterable[str]) -> None:
    known = set(known)
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{key}.{unknown[0]}", f"unknown key (known: {', '.join(sorted(known))})")


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _check(key: str, v: Any, typ: Any, old: typing.Callable[[], Any]) -> Any:
    """v as a value of typ; `old()`: the value it replaces (a table merges into it)."""
    origin = typing.get_origin(typ)
    if origin is tuple:
        if not isinstance(v, list):
            raise ConfigError(key, f"expected an array, got {type(v).__name__} {v!r}")
        args = typing.get_args(typ)
        item = args[0]
        return tuple(_check(f"{key}[{i}]", x, item, old) for i, x in enumerate(v))
    if origin is dict:
        if not isinstance(v, dict):
            raise ConfigError(key, f"expected a table, got {type(v).__name__} {v!r}")
        kt, vt = typing.get_args(typ)
        if kt is not str:
            raise TypeError(f"{key}: unsupported field type {typ!r}")
        return {**(old() or {}), **{k: _check(f"{key}.{k}", x, vt, old) for k, x in v.items()}}
    if dataclasses.is_dataclass(typ):
        if not isinstance(v, dict):
            raise ConfigError(key, f"expected a table, got {type(v).__name__} {v!r}")
        return _build(key, v, typ, old())
    if typ not in (bool, int, float, str):
        raise TypeError(f"{key}: unsupported field type {typ!r}")
    return _coerce(key, v, typ)  # the car config's own check (non-finite numbers are refused at load)
