"""Round trips of every message type, and validation: malformed payloads only ever raise SchemaError."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas import Header, SchemaError, decode, decode_as, encode, keys, peek_header
from schemas import messages as m
from schemas.fields import Kind

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _strategy_for(kind: Kind) -> st.SearchStrategy:
    name = kind.name
    if name == "f64":
        return st.floats(allow_nan=False, allow_infinity=False, width=64)
    if name == "f64?":
        return st.floats(width=64)
    if name == "int":
        lo, hi = kind.bounds
        return st.integers(max(lo, -(2**40)), min(hi, 2**40))
    if name == "bool":
        return st.booleans()
    if name == "str":
        return st.text(max_size=20)
    if name == "bytes":
        return st.binary(max_size=64)
    if name == "counters":
        return st.dictionaries(st.text(max_size=8), st.integers(-100, 100) | st.floats(-1e6, 1e6), max_size=5)
    if name.startswith("array["):
        default = kind.default()
        n = st.integers(0, 5)

        def build(count: int, seed: int) -> np.ndarray:
            shape = tuple(count if s == 0 else s for s in default.shape) if default.size == 0 else default.shape
            rng = np.random.default_rng(seed)
            a = rng.normal(size=shape) * 100
            return a.astype(default.dtype)

        return st.builds(build, n, st.integers(0, 2**32 - 1))
    return st.just(kind.default())  # enums


def _message_strategy(cls: type[m.Message]) -> st.SearchStrategy:
    fields = {name: _strategy_for(kind) for name, kind in cls.kinds()}
    header = st.builds(Header, st.integers(0, 2**63 - 1), st.integers(0, 2**32), st.text(max_size=10))
    return st.builds(cls, header=header, **fields)


def _key_for(cls: type[m.Message]) -> str:
    stream = next(s for s in keys.STREAMS if s.type is cls)
    names = [c[1:-1] for c in stream.template.split("/") if c.startswith("{")]
    return stream.key(**{n: "1" for n in names})


def _equal(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    return a == b


@pytest.mark.parametrize("cls", m.ALL_TYPES, ids=lambda c: c.__name__)
def test_round_trip_every_type(cls: type[m.Message]) -> None:
    key = _key_for(cls)

    @SETTINGS
    @given(_message_strategy(cls))
    def check(msg: m.Message) -> None:
        payload = encode(msg)
        back = decode(key, payload)
        assert type(back) is cls
        assert back.header.stamp == msg.header.stamp and back.header.seq == msg.header.seq
        for f in dataclasses.fields(cls):
            if f.name != "header":
                assert _equal(getattr(msg, f.name), getattr(back, f.name)), f.name
        assert encode(back) == payload  # decode -> encode is byte-identical
        assert peek_header(payload).stamp == msg.header.stamp

    check()


def test_every_stream_has_a_type_and_resolves() -> None:
    for s in keys.STREAMS:
        names = [c[1:-1] for c in s.template.split("/") if c.startswith("{")]
        k = s.key(**{n: "x" for n in names})
        assert keys.stream_for(k) is s
    assert keys.type_for("fsd/raw/can/vehicle") is m.CanFrame
    assert keys.type_for("fsd/sensor/gnss/2") is m.GnssFix
    assert keys.type_for("fsd/nothing") is None


def _imu_payload() -> bytes:
    return encode(m.Imu(header=Header(10, 2, ""), accel=np.ones(3), gyro=np.zeros(3), mag=np.zeros(3)))


def _tamper(field: str, value: object) -> bytes:
    obj = msgpack.unpackb(_imu_payload())
    if value is KeyError:
        del obj[field]
    else:
        obj[field] = value
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize(
    ("field", "value", "reason"),
    [
        ("accel", KeyError, "missing"),
        ("accel", ["<f8", [2], np.zeros(2).tobytes()], "shape"),
        ("accel", ["<f4", [3], np.zeros(3, "<f4").tobytes()], "dtype"),
        ("accel", ["<f8", [3], b"\x00" * 7], "bytes for shape"),
        ("accel", ["<f8", [3], np.array([0, np.nan, 0]).tobytes()], "non-finite"),
        ("temperature", "hot", "expected a number"),
        ("h", [1, 2, "body", 99], "unknown version"),
        ("h", [-1, 2, "body", 1], "non-negative"),
        ("extra", 1, "unexpected field"),
    ],
)
def test_validation_names_key_and_field(field: str, value: object, reason: str) -> None:
    with pytest.raises(SchemaError) as e:
        decode("fsd/sensor/imu", _tamper(field, value))
    assert e.value.key == "fsd/sensor/imu"
    assert reason in e.value.reason
    assert e.value.field in (field, "header.version", "header.stamp", "header")


def test_nan_only_where_allowed() -> None:
    ok = m.Imu(accel=np.ones(3), gyro=np.zeros(3), mag=np.full(3, np.nan), temperature=math.nan)
    assert math.isnan(decode_as(m.Imu, encode(ok)).temperature)
    with pytest.raises(SchemaError, match="accel"):
        encode(m.Imu(accel=np.array([1.0, np.inf, 0.0]), gyro=np.zeros(3), mag=np.zeros(3)))


def test_unknown_key_is_a_schema_error() -> None:
    with pytest.raises(SchemaError, match="no message type"):
        decode("fsd/unknown/thing", _imu_payload())


@SETTINGS
@given(st.binary(max_size=300), st.sampled_from([s.pattern.replace("*", "1") for s in keys.STREAMS]))
def test_random_bytes_only_raise_schema_error(data: bytes, key: str) -> None:
    try:
        decode(key, data)
    except SchemaError:
        pass


@SETTINGS
@given(st.data())
def test_mutated_payloads_only_raise_schema_error(data: st.DataObject) -> None:
    payload = bytearray(_imu_payload())
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] = data.draw(st.integers(0, 255))
    try:
        decode("fsd/sensor/imu", bytes(payload))
    except SchemaError:
        pass
