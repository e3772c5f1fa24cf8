"""The project DBCs: every message's layout bit-exact, quantisation, ranges and rates."""

from __future__ import annotations

import math

import cantools
import pytest

from services.gateway.dbc_map import DEFAULT_DBC_PATHS, load_dbcs

DBCS = load_dbcs()


def pack_le(fields: list[tuple[int, int, bool, int]], length: int) -> bytes:
    """Independent Intel (little-endian) packer: (start bit, bit length, signed, raw value)."""
    word = 0
    for start, n, signed, raw in fields:
        if signed:
            assert -(1 << (n - 1)) <= raw < 1 << (n - 1)
            raw &= (1 << n) - 1
        assert 0 <= raw < 1 << n
        word |= raw << start
    return word.to_bytes(length, "little")


# message -> {signal: (start, length, signed, raw)}, raw values chosen to exercise sign bits and extremes
LAYOUTS: dict[str, tuple[str, dict[str, tuple[int, int, bool, int]]]] = {
    "GNSS_PPS": ("vehicle", {"GNSS_PPS_Counter": (0, 4, False, 11)}),
    "GNSS_Time": (
        "vehicle",
        {
            "GNSS_Week": (0, 16, False, 2420),
            "GNSS_TOW": (16, 30, False, 604_799_000),
            "GNSS_Time_Valid": (46, 1, False, 1),
            "GNSS_Time_Counter": (48, 4, False, 15),
            "GNSS_PPS_Ref": (52, 4, False, 9),
            "GNSS_Time_CRC": (56, 8, False, 0xA5),
        },
    ),
    "WheelSpeeds": (
        "vehicle",
        {
            "WheelSpeed_FL": (0, 13, False, 8191),
            "WheelSpeed_FR": (13, 13, False, 1),
            "WheelSpeed_RL": (26, 13, False, 4096),
            "WheelSpeed_RR": (39, 13, False, 617),
            "WheelSpeeds_Counter": (52, 4, False, 7),
            "WheelSpeeds_CRC": (56, 8, False, 0x3C),
        },
    ),
    "SteeringAngle": (
        "vehicle",
        {
            "Steering_Angle": (0, 16, True, -4500),
            "Steering_Counter": (16, 4, False, 2),
            "Steering_CRC": (24, 8, False, 0xFF),
        },
    ),
    "BrakePressure": (
        "vehicle",
        {
            "Brake_Pressure_Front": (0, 16, True, 25000),
            "Brake_Pressure_Rear": (16, 16, True, -1000),
            "Brake_Counter": (32, 4, False, 1),
            "Brake_CRC": (40, 8, False, 0x01),
        },
    ),
    "DV_Throttle": (
        "vehicle",
        {
            "DV_Throttle_Req": (0, 16, False, 10000),
            "DV_Throttle_Counter": (16, 4, False, 3),
            "DV_Throttle_CRC": (24, 8, False, 0x80),
        },
    ),
    "DV_Steer": (
        "vehicle",
        {
            "DV_Steer_AngleReq": (0, 16, True, -3000),
            "DV_Steer_Counter": (16, 4, False, 4),
            "DV_Steer_CRC": (24, 8, False, 0x7F),
        },
    ),
    "DV_Brake": (
        "vehicle",
        {
            "DV_Brake_Req": (0, 16, False, 15000),
            "DV_Brake_Counter": (16, 4, False, 5),
            "DV_Brake_CRC": (24, 8, False, 0x10),
        },
    ),
    "DV_Shift": (
        "vehicle",
        {
            "DV_Gear_Req": (0, 4, False, 6),
            "DV_Clutch_Req": (8, 8, False, 200),
            "DV_Shift_Counter": (16, 4, False, 6),
            "DV_Shift_CRC": (24, 8, False, 0x42),
        },
    ),
    "DV_Status": (
        "vehicle",
        {"DV_AS_State": (0, 4, False, 5), "DV_Status_Counter": (8, 4, False, 8), "DV_Status_CRC": (16, 8, False, 9)},
    ),
    "Correvit_Motion": (
        "sensors",
        {
            "Correvit_Vx": (0, 17, True, -65536),
            "Correvit_Vy": (17, 15, True, 16383),
            "Correvit_Speed": (32, 16, False, 65535),
            "Correvit_Angle": (48, 12, True, -1800),
            "Correvit_Motion_Counter": (60, 4, False, 12),
        },
    ),
    "Correvit_Info": (
        "sensors",
        {
            "Correvit_Distance": (0, 32, False, 4_000_000_000),
            "Correvit_State": (32, 8, False, 3),
            "Correvit_Quality": (40, 8, False, 100),
            "Correvit_Info_Counter": (48, 4, False, 13),
        },
    ),
}


def test_every_message_has_a_layout_test():
    names = {m.name for db in DBCS.values() for m in db.messages}
    assert names == set(LAYOUTS)


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_layout_bit_exact(name):
    bus, layout = LAYOUTS[name]
    msg = DBCS[bus].get_message_by_name(name)
    assert {s.name for s in msg.signals} == set(layout)
    for sig in msg.signals:
        start, n, signed, _ = layout[sig.name]
        assert (sig.start, sig.length, sig.is_signed, sig.byte_order) == (start, n, signed, "little_endian")
    raw = {k: v[3] for k, v in layout.items()}
    want = pack_le(list(layout.values()), msg.length)
    assert msg.encode(raw, scaling=False, strict=False) == want
    assert msg.decode(want, scaling=False, decode_choices=False) == raw


@pytest.mark.parametrize(
    ("bus", "message", "signal", "value", "decoded"),
    [
        ("sensors", "Correvit_Motion", "Correvit_Vx", 12.3456, 12346 * 0.001),
        ("sensors", "Correvit_Motion", "Correvit_Vx", -0.0014, -1 * 0.001),
        ("sensors", "Correvit_Motion", "Correvit_Vy", -0.5004, -500 * 0.001),
        ("sensors", "Correvit_Motion", "Correvit_Angle", 3.26, 33 * 0.1),
        ("vehicle", "WheelSpeeds", "WheelSpeed_FL", 123.45, 617 * 0.2),
        ("vehicle", "SteeringAngle", "Steering_Angle", -12.344, -1234 * 0.01),
        ("vehicle", "BrakePressure", "Brake_Pressure_Front", 45.678, 4568 * 0.01),
        ("vehicle", "GNSS_Time", "GNSS_TOW", 345_601_000, 345_601_000),
    ],
)
def test_quantisation(bus, message, signal, value, decoded):
    msg = DBCS[bus].get_message_by_name(message)
    values = {s.name: (value if s.name == signal else (s.minimum if (s.minimum or 0) > 0 else 0)) for s in msg.signals}
    out = msg.decode(msg.encode(values), decode_choices=False)
    assert out[signal] == decoded


def test_resolutions_keep_noise_figures():
    """Quantisation noise (step / sqrt 12) stays well below the sensors' noise (protocols.md section 6)."""
    motion = DBCS["sensors"].get_message_by_name("Correvit_Motion")
    vx, angle = motion.get_signal_by_name("Correvit_Vx"), motion.get_signal_by_name("Correvit_Angle")
    assert vx.scale == 0.001  # 0.2 % of 1 m/s = 2 mm/s >> 0.29 mm/s
    assert math.radians(angle.scale) / math.sqrt(12) < math.radians(0.2) / 5
    wheels = DBCS["vehicle"].get_message_by_name("WheelSpeeds").get_signal_by_name("WheelSpeed_FL")
    assert wheels.scale * 2 * math.pi / 60 * 0.25 < 0.01  # < 1 cm/s at a 0.25 m wheel radius


def test_strict_encode_refuses_out_of_range():
    msg = DBCS["vehicle"].get_message_by_name("SteeringAngle")
    with pytest.raises(cantools.database.EncodeError):
        msg.encode({"Steering_Angle": 46.0, "Steering_Counter": 0, "Steering_CRC": 0})


def test_rates_and_buses():
    cycle = {m.name: m.cycle_time for db in DBCS.values() for m in db.messages}
    assert cycle["WheelSpeeds"] == cycle["SteeringAngle"] == cycle["BrakePressure"] == 10  # 100 Hz
    assert cycle["Correvit_Motion"] == 4  # 250 Hz
    assert cycle["GNSS_Time"] == cycle["GNSS_PPS"] == 1000
    assert DEFAULT_DBC_PATHS["sensors"].name == "sensors.dbc"
    ids = sorted(m.frame_id for db in DBCS.values() for m in db.messages)
    assert ids[0] == DBCS["vehicle"].get_message_by_name("GNSS_PPS").frame_id  # PPS has the highest priority
    assert all(i <= 0x7FF for i in ids)
