"""CommandEncoder allow-list and refusals; StreamEncoder writes the car's frames."""

from __future__ import annotations

import pytest

from services.gateway.commands import (
    DEFAULT_ALLOW_LIST,
    CommandEncoder,
    CommandRefused,
    EncodeError,
    StreamEncoder,
)
from services.gateway.dbc_map import load_dbcs
from services.gateway.decoder import crc8_j1850

DBCS = load_dbcs()


def test_allowed_command_bytes_exact_and_counter_rolls():
    enc = CommandEncoder(DBCS, DEFAULT_ALLOW_LIST)
    frames = [
        enc.encode({"bus": "vehicle", "message": "DV_Steer", "signals": {"DV_Steer_AngleReq": -5.0}}) for _ in range(17)
    ]
    bus, ident, data = frames[0]
    assert (bus, ident) == ("vehicle", 0x181)
    raw = (-500) & 0xFFFF  # -5.00 deg at 0.01 deg
    body = raw.to_bytes(2, "little") + bytes([0])
    assert data == body + bytes([crc8_j1850(b"\x81\x01" + body)])
    assert [f[2][2] & 0x0F for f in frames] == [*range(16), 0]
    assert enc.sent["DV_Steer"] == 17


def test_allow_list_by_id():
    enc = CommandEncoder(DBCS, {"vehicle": [0x180]})
    _, ident, data = enc.encode({"bus": "vehicle", "message": 0x180, "signals": {"DV_Throttle_Req": 12.5}})
    assert ident == 0x180 and data[:2] == (1250).to_bytes(2, "little")
    with pytest.raises(CommandRefused, match="not_allowed"):
        enc.encode({"bus": "vehicle", "message": "DV_Steer", "signals": {"DV_Steer_AngleReq": 0.0}})


@pytest.mark.parametrize(
    ("command", "reason"),
    [
        ({"bus": "vehicle", "message": "WheelSpeeds", "signals": {}}, "not_allowed"),
        ({"bus": "sensors", "message": "Correvit_Motion", "signals": {}}, "not_allowed"),
        ({"bus": "can5", "message": "DV_Steer", "signals": {}}, "unknown_bus"),
        ({"bus": "vehicle", "message": "DV_Fly", "signals": {}}, "unknown_message"),
        ({"bus": "vehicle", "message": 0x7FF, "signals": {}}, "unknown_message"),
        ({"bus": "vehicle", "message": "DV_Steer", "signals": {"DV_Steer_AngleReq": 31.0}}, "bad_signals"),
        ({"bus": "vehicle", "message": "DV_Steer", "signals": {"Bogus": 1}}, "bad_signals"),
        ({"bus": "vehicle", "message": "DV_Steer", "signals": {}}, "bad_signals"),
        ({"bus": "vehicle", "message": "DV_Steer", "signals": {"DV_Steer_AngleReq": "left"}}, "bad_signals"),
        ({"bus": "vehicle", "message": "DV_Steer", "signals": [1]}, "malformed"),
        ("steer left", "malformed"),
    ],
)
def test_refusals_counted_with_reason(command, reason):
    enc = CommandEncoder(DBCS, DEFAULT_ALLOW_LIST)
    with pytest.raises(CommandRefused) as err:
        enc.encode(command)
    assert err.value.reason == reason
    assert enc.refusals == {reason: 1}
    assert sum(enc.sent.values()) == 0


def test_allow_list_must_name_known_messages():
    with pytest.raises(CommandRefused, match="allow_list"):
        CommandEncoder(DBCS, {"vehicle": ["DV_Warp"]})


def test_stream_encoder_errors():
    enc = StreamEncoder(DBCS)
    with pytest.raises(EncodeError, match="unknown stream"):
        enc.encode_stream("lidar", {})
    with pytest.raises(EncodeError, match="omega"):
        enc.encode_stream("wheels", {"omega": [1.0, 2.0]})
    with pytest.raises(EncodeError, match="'vy'"):
        enc.encode_stream("correvit", {"vx": 1.0, "speed": 1.0, "angle": 0.0})
    with pytest.raises(EncodeError, match="Steering_Angle"):
        enc.encode_stream("steering", {"angle": 1.0})  # 57 deg > 45


def test_stream_encoder_extra_signals_and_defaults():
    enc = StreamEncoder(DBCS)
    _, _, data = enc.encode_stream("gnss_time", {"week": 2420, "tow_ns": 1_000_000_000})
    assert data[5] >> 6 & 1 == 0  # valid flag defaults to 0 when not given ... and is settable:
    _, _, data = enc.encode_stream("correvit_info", {"distance": 1.0, "state": 0}, extra={"Correvit_Quality": 55})
    assert data[5] == 55
