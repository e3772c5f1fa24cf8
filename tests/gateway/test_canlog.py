"""decode_log: candump .log, ASC and BLF files of the same frames decode to the same JSON lines."""

from __future__ import annotations

import json

import can
import pytest

from services.gateway.canlog import CanLogError, decode_log
from services.gateway.commands import StreamEncoder
from services.gateway.dbc_map import DEFAULT_DBC_PATHS, load_dbcs

T0 = 1_780_315_200.0  # whole second: ASC headers keep the start time to the millisecond only


CHANNEL_OF = {"vehicle": "can0", "sensors": "can1"}  # as the car's candump names them


def frames() -> list[can.Message]:
    enc = StreamEncoder(load_dbcs())
    out = []

    def add(t: float, bus: str, ident: int, data: bytes, **kw) -> None:
        out.append(
            can.Message(
                timestamp=T0 + t,
                arbitration_id=ident,
                data=data,
                channel=CHANNEL_OF.get(bus, bus),
                is_extended_id=ident > 0x7FF,
                **kw,
            )
        )

    for i in range(20):
        t = i * 0.004 + 0.000017 * i
        add(t, *enc.encode_stream("correvit", {"vx": 10 + i * 0.01, "vy": -0.2, "speed": 10.0, "angle": 0.01}))
        if i % 2 == 0:
            add(t + 0.0005, *enc.encode_stream("wheels", {"omega": [40.0, 40.1, 40.2, 40.3]}))
    enc.encode_stream("wheels", {"omega": [0.0] * 4})  # this frame is lost: a counter gap
    add(0.1, *enc.encode_stream("wheels", {"omega": [1.0] * 4}))
    add(0.101, "can0", 0x7E0, b"\x01\x02")  # not in the DBC
    add(0.102, "can0", 0x100, b"\x00" * 7)  # wrong DLC
    bus, ident, data = enc.encode_stream("steering", {"angle": 0.1})
    add(0.103, bus, ident, data[:3] + bytes([data[3] ^ 0xFF]))  # broken CRC
    add(0.104, "can1", 0x18FF1234, b"\xaa" * 8)  # extended, unknown
    return out


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    paths = {}
    for ext in ("log", "asc", "blf"):
        paths[ext] = d / f"run.{ext}"
        writer = can.Logger(str(paths[ext]))
        for m in frames():
            writer.on_message_received(m)
        writer.stop()
    return paths


CHANNELS = {"can0": "vehicle", "can1": "sensors"}  # the car's channels -> logical bus names


def decode(path):
    return [json.dumps(r, sort_keys=True) for r in decode_log(path, DEFAULT_DBC_PATHS, CHANNELS)]


def test_all_formats_same_lines(logs):
    lines = {ext: decode(p) for ext, p in logs.items()}
    assert lines["log"] == lines["asc"] == lines["blf"]
    assert len(lines["log"]) == len(frames()) + 1


def test_records_and_summary(logs):
    recs = list(decode_log(logs["blf"], DEFAULT_DBC_PATHS, CHANNELS))
    first = recs[0]
    assert first["time"] == T0 and first["bus"] == "sensors" and first["message"] == "Correvit_Motion"
    assert first["signals"] == {
        "Correvit_Vx": 10.0,
        "Correvit_Vy": -0.2,
        "Correvit_Speed": 10.0,
        "Correvit_Angle": 6 * 0.1,
        "Correvit_Motion_Counter": 0,
    }
    assert recs[2]["signals"]["Correvit_Vx"] == pytest.approx(10.01, abs=1e-12)
    assert recs[2]["time"] == round(T0 + 0.004017, 6)
    statuses = [r["status"] for r in recs[-6:-1]]
    assert statuses == ["ok", "unknown", "wrong_dlc", "checksum", "unknown"]
    assert recs[-2]["extended"] is True
    assert recs[-1] == {
        "summary": True,
        "frames": 35,
        "decoded": 31,
        "unknown": 2,
        "rejected": 2,
        "other": 0,
        "reasons": {"wrong_dlc": 1, "checksum": 1},
        "counter_gaps": 1,
        "frames_lost": 1,
        "counter_repeats": 0,
    }


def test_single_dbc_list_and_channel_map(logs, tmp_path):
    recs = list(decode_log(logs["asc"], [DEFAULT_DBC_PATHS["sensors"]], bus_of_channel={1: "sensors", 0: "vehicle"}))
    assert recs[0]["bus"] == "sensors" and recs[0]["message"] == "Correvit_Motion"
    assert recs[1]["bus"] == "vehicle" and recs[1]["status"] == "unknown"  # vehicle DBC not given
    assert recs[-1]["decoded"] == 20


def test_bad_files(tmp_path):
    with pytest.raises(CanLogError, match="no such file"):
        list(decode_log(tmp_path / "nope.log", DEFAULT_DBC_PATHS))
    bad = tmp_path / "bad.blf"
    bad.write_bytes(b"LOGG" + b"\x00" * 10)
    with pytest.raises(CanLogError):
        list(decode_log(bad, DEFAULT_DBC_PATHS))


def test_times_keep_microseconds(logs):
    times = [r["time"] for r in decode_log(logs["log"], DEFAULT_DBC_PATHS, CHANNELS) if "time" in r]
    assert round((times[2] - T0) * 1e6) == 4017  # float seconds near 1.8e9 resolve ~0.24 us
