"""Field kinds of message schemas: how each field is written to msgpack and validated when read back.

Every message field is declared with one of the constructors below (``f64()``, ``array("<f4", (-1, 3))``, ...).
Each kind knows how to turn a Python value into msgpack-ready data and back, and raises ``FieldError`` with a
reason when the wire value is wrong. ``schemas.codec`` adds the key expression and the field name.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from enum import IntEnum
from typing import Any

import numpy as np


class FieldError(ValueError):
    """A single field failed validation; the codec turns it into a SchemaError naming key and field."""


@dataclasses.dataclass(frozen=True, slots=True)
class Kind:
    """How one field travels: to_wire (Python -> msgpack data) and from_wire (msgpack data -> Python, checked)."""

    name: str
    to_wire: Callable[[Any], Any]
    from_wire: Callable[[Any], Any]
    default: Callable[[], Any]
    bounds: tuple[int, int] | None = None  # integers: the allowed range


def _check_float(v: Any, nan_ok: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, (float, int)):
        raise FieldError(f"expected a number, got {type(v).__name__}")
    f = float(v)
    if not nan_ok and not math.isfinite(f):
        raise FieldError(f"non-finite value {f}")
    return f


def f64(nan_ok: bool = False) -> Kind:
    """A float; NaN/inf only where ``nan_ok`` (a field that may be unknown)."""
    return Kind(
        "f64?" if nan_ok else "f64",
        lambda v: _check_float(v, nan_ok),
        lambda v: _check_float(v, nan_ok),
        lambda: math.nan if nan_ok else 0.0,
    )


def integer(lo: int = -(2**63), hi: int = 2**64 - 1) -> Kind:
    """An integer in [lo, hi]."""

    def check(v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise FieldError(f"expected an integer, got {type(v).__name__}")
        if not lo <= v <= hi:
            raise FieldError(f"integer {v} outside [{lo}, {hi}]")
        return v

    return Kind("int", check, check, lambda: 0 if lo <= 0 <= hi else lo, (lo, hi))


def boolean() -> Kind:
    def check(v: Any) -> bool:
        if not isinstance(v, bool):
            raise FieldError(f"expected a bool, got {type(v).__name__}")
        return v

    return Kind("bool", check, check, lambda: False)


def text(max_len: int = 4096) -> Kind:
    def check(v: Any) -> str:
        if not isinstance(v, str):
            raise FieldError(f"expected a string, got {type(v).__name__}")
        if len(v) > max_len:
            raise FieldError(f"string longer than {max_len}")
        return v

    return Kind("str", check, check, str)


def raw(max_len: int = 1 << 24) -> Kind:
    """Opaque bytes (a CAN payload, a VN-300 packet, an Ouster packet), carried untouched."""

    def check(v: Any) -> bytes:
        if isinstance(v, (bytearray, memoryview)):
            v = bytes(v)
        if not isinstance(v, bytes):
            raise FieldError(f"expected bytes, got {type(v).__name__}")
        if len(v) > max_len:
            raise FieldError(f"{len(v)} bytes, more than {max_len}")
        return v

    return Kind("bytes", check, check, bytes)


def enum(cls: type[IntEnum]) -> Kind:
    def check(v: Any) -> IntEnum:
        if isinstance(v, bool) or not isinstance(v, int):
            raise FieldError(f"expected an integer code of {cls.__name__}, got {type(v).__name__}")
        try:
            return cls(v)
        except ValueError:
            raise FieldError(f"{v} is not a {cls.__name__}") from None

    return Kind(cls.__name__, lambda v: int(check(v)), check, lambda: cls(next(iter(cls)).value))


def counters(max_items: int = 256) -> Kind:
    """A flat mapping name -> number (rates, counts, signal values)."""

    def check(v: Any) -> dict[str, float | int]:
        if not isinstance(v, dict):
            raise FieldError(f"expected a mapping, got {type(v).__name__}")
        if len(v) > max_items:
            raise FieldError(f"more than {max_items} entries")
        out: dict[str, float | int] = {}
        for k, x in v.items():
            if not isinstance(k, str):
                raise FieldError("mapping key is not a string")
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise FieldError(f"entry {k!r} is not a number")
            out[k] = x
        return out

    return Kind("counters", check, check, dict)


def array(dtype: str, shape: tuple[int, ...], nan_ok: bool = False) -> Kind:
    """A numeric array as [dtype, shape, raw little-endian bytes]; -1 in ``shape`` is a free dimension.

    A fixed-shape array (no -1) that is exactly what the schema says takes a fast path each way (a message is
    mostly small fixed arrays: a 3-vector's full checks cost ~8 µs of a 39 µs IMU decode); anything else goes
    through the full checks, which name what is wrong."""
    dt = np.dtype(dtype).newbyteorder("<")
    check_finite = dt.kind == "f" and not nan_ok
    fixed = tuple(shape) if all(s != -1 for s in shape) else None
    fixed_list = list(shape)
    fixed_bytes = math.prod(shape) * dt.itemsize if fixed is not None else -1
    small = fixed is not None and math.prod(shape) <= SMALL_ARRAY

    def finite(a: np.ndarray) -> bool:
        if small:  # a Python loop beats two numpy calls on a handful of numbers
            return all(map(math.isfinite, a.ravel().tolist()))
        return bool(np.isfinite(a).all())

    def check_shape(a: np.ndarray) -> None:
        if a.ndim != len(shape) or any(s != -1 and s != n for s, n in zip(shape, a.shape, strict=False)):
            raise FieldError(f"shape {a.shape} does not match {shape}")
        if check_finite and a.size and not finite(a):
            raise FieldError("non-finite value in array")

    def to_wire(v: Any) -> list[Any]:
        if (type(v) is np.ndarray and v.dtype == dt and v.shape == fixed and v.flags.c_contiguous
                and (not check_finite or finite(v))):
            return [dt.str, fixed_list, v.tobytes()]
        a = np.asarray(v)
        if a.dtype != dt:
            if a.dtype.kind in "fiub" and dt.kind in "fiu":
                a = a.astype(dt)
            else:
                raise FieldError(f"dtype {a.dtype} cannot be written as {dt.str}")
        check_shape(a)
        return [dt.str, list(a.shape), np.ascontiguousarray(a).tobytes()]

    def from_wire(v: Any) -> np.ndarray:
        if fixed is not None and type(v) is list and len(v) == 3:
            dstr, shp, data = v
            if (dstr == dt.str and shp == fixed_list and _ints(shp) and type(data) is bytes
                    and len(data) == fixed_bytes):
                a = np.frombuffer(data, dtype=dt).reshape(fixed)
                if not check_finite or finite(a):
                    return a
        return checked_from_wire(v)

    def checked_from_wire(v: Any) -> np.ndarray:
        if not isinstance(v, (list, tuple)) or len(v) != 3:
            raise FieldError("expected an array as [dtype, shape, bytes]")
        dstr, shp, data = v
        if dstr != dt.str:
            raise FieldError(f"dtype {dstr!r}, expected {dt.str!r}")
        if not isinstance(shp, (list, tuple)) or not all(
            isinstance(n, int) and not isinstance(n, bool) and 0 <= n < 2**31 for n in shp
        ):
            raise FieldError("bad shape")
        if not isinstance(data, bytes):
            raise FieldError("array data is not bytes")
        count = math.prod(shp)
        if count * dt.itemsize != len(data):
            raise FieldError(f"{len(data)} bytes for shape {tuple(shp)} of {dt.str}")
        a = np.frombuffer(data, dtype=dt).reshape(shp)
        check_shape(a)
        return a

    def default() -> np.ndarray:
        return np.zeros(tuple(0 if s == -1 else s for s in shape), dtype=dt)

    return Kind(f"array[{dt.str},{shape}]", to_wire, from_wire, default)


SMALL_ARRAY = 64  # elements


def _ints(shape: list) -> bool:
    """Every entry a plain int (msgpack's True would compare equal to 1)."""
    return all(type(n) is int for n in shape)


def field(kind: Kind, doc: str = "") -> Any:
    """Declare a dataclass field of a message with its wire kind (and a short doc with unit and frame)."""
    return dataclasses.field(default_factory=kind.default, metadata={"kind": kind, "doc": doc})
