"""GatewayCore over the frames CanWire writes: values, stamps on the global base, sync, bad input, commands."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from schemas import Header, decode, encode, keys
from schemas import messages as m
from services.common.record import Record
from services.common.timebase import NS_PER_S, SIM_EPOCH_NS, unix_to_gps_ns
from services.gateway.core import GatewaySettings
from services.gateway.dbc_map import GatewayConfigError
from services.gateway.decoder import frame_crc
from services.gateway.service import ClockStateSaver, build_core, load_clock_state
from services.gateway.sources import BusWriters
from services.runtime.harness import drive
from services.runtime.node import Sink
from tests.gateway.drive import OFFSET_NS, RATES_HZ, Drive, can_frames, config, raw

QUANT = {  # half a DBC step, in SI
    "wheels": 0.1 * 2 * math.pi / 60,
    "steering": math.radians(0.005),
    "brakes": 500.0,
    "correvit": 0.0005,
}
KIND_OF_KEY = {keys.WHEELS.key(): "wheels", keys.STEERING.key(): "steering", keys.BRAKES.key(): "brakes",
               keys.CORREVIT.key(): "correvit"}


@pytest.fixture(scope="module")
def run():
    d = Drive(seconds=6.0)
    core = build_core(GatewaySettings.from_config(config()))
    outs = [o for key, f in can_frames(d.frames) for o in core.handle(key, f)]
    return d, core, outs


def values_of(msg: m.Message) -> dict[str, object]:
    return {n: getattr(msg, n) for n, _ in msg.kinds()}


def test_values_reproduce_inputs_within_quantisation(run):
    d, _, outs = run
    n = {k: 0 for k in RATES_HZ}
    for key, msg in outs:
        kind = KIND_OF_KEY.get(key)
        if kind is None:
            continue
        period = NS_PER_S // RATES_HZ[kind]
        t_true = SIM_EPOCH_NS + round((msg.header.stamp - SIM_EPOCH_NS) / period) * period
        want = d.measured[(kind, t_true)]
        got = values_of(msg)
        for field, v in want.items():
            tol = QUANT[kind] if not (kind == "correvit" and field == "angle") else math.radians(0.05) + 1e-12
            assert np.allclose(got[field], v, atol=tol + 1e-9, rtol=0), (kind, field, got[field], v)
        n[kind] += 1
    # everything after the sync (3 PPS samples: t = 2 s) is published
    assert n == {k: round(4 * hz) for k, hz in RATES_HZ.items()}


def test_stamps_are_measurement_times_within_1ms(run):
    d, core, outs = run
    errors = []
    for key, msg in outs:
        kind = KIND_OF_KEY.get(key)
        if kind is None:
            continue
        period = NS_PER_S // RATES_HZ[kind]
        t_true = SIM_EPOCH_NS + round((msg.header.stamp - SIM_EPOCH_NS) / period) * period
        assert (kind, t_true) in d.measured
        errors.append(msg.header.stamp - t_true)
    e = np.abs(np.array(errors, float))
    assert e.max() < 1e6  # 1 ms, with a -1.7e9 s offset, 25 ppm drift and 0.1 ms jitter
    # the configured 0.2 ms latency is removed: what is left is the fit's noise over a few PPS samples
    assert abs(np.mean(errors)) < 150_000 and np.median(e) < 250_000
    q = core.details()
    assert q["clock.synced"] == 1.0 and abs(q["clock.drift_ppm"] - 25.0) < 5.0
    assert q["clock.offset_s"] == pytest.approx(-1.7e9, abs=1e-3)
    assert q["clock.residual_rms_us"] < 150


def test_gnss_time_published_with_labelled_edge(run):
    _, _, outs = run
    times = [msg for key, msg in outs if key == keys.GNSS_TIME.key()]
    assert [t.header.stamp for t in times] == [SIM_EPOCH_NS + s * NS_PER_S for s in range(6)]
    assert all(t.source == "can" and t.leap_s == 18 for t in times)
    assert (times[0].week * 604_800 * NS_PER_S + times[0].tow_ns) == SIM_EPOCH_NS


def test_unsynced_frames_dropped_and_counted(run):
    d, core, outs = run
    # before the third PPS sample (t < 2 s): 2 s of every sensor, never published
    assert core.counts["unsynced"] == sum(2 * hz for hz in RATES_HZ.values())
    assert min(msg.header.stamp for key, msg in outs if key in KIND_OF_KEY) >= SIM_EPOCH_NS + 2 * NS_PER_S - 10**6
    # no PPS at all: nothing but GNSS time comes out
    core2 = build_core(GatewaySettings.from_config(config()))
    no_pps = [(k, f) for k, f in can_frames(d.frames) if f.arbitration_id != 0x010]
    outs2 = [o for k, f in no_pps for o in core2.handle(k, f)]
    assert {k for k, _ in outs2} == {keys.GNSS_TIME.key()}
    assert core2.details()["clock.synced"] == 0.0
    # raw frame stamps before a fit: the host clock read as Unix time
    assert core2.estimate_global(10**18) == unix_to_gps_ns(10**18)


def test_bad_inputs_counted_never_raise():
    core = build_core(GatewaySettings.from_config(config()))
    steer = core.decoder.streams["steering"].message

    def steering(raw_angle: int, counter: int, crc_ok: bool = True) -> bytes:
        data = bytearray((raw_angle & 0xFFFF).to_bytes(2, "little") + bytes([counter, 0]))
        data[3] = frame_crc(steer.frame_id, False, bytes(data), 3) ^ (0 if crc_ok else 0x5A)
        return bytes(data)

    key = keys.RAW_CAN.key("vehicle")
    cases = [
        raw("vehicle", 0x110, steering(100, 0), 1, 0),  # fine (unsynced: dropped, counted)
        raw("vehicle", 0x7AB, b"\x00" * 8, 2, 1),  # unknown id
        raw("vehicle", 0x110, steering(100, 1)[:3], 3, 2),  # wrong DLC
        raw("vehicle", 0x110, steering(5000, 1), 4, 3),  # 50 deg: out of range
        raw("vehicle", 0x110, steering(100, 1, crc_ok=False), 5, 4),  # checksum
        raw("vehicle", 0x110, steering(100, 4), 6, 5),  # counter 0 -> 4: a gap of 3 frames
        raw("vehicle", 0x110, steering(100, 4), 7, 6),  # repeated counter
    ]
    for f in cases:
        assert core.handle(key, f) == ()
    assert core.handle(key, cases[-1]) == ()  # the same frame again: its counter repeats
    assert core.handle(keys.RAW_CAN.key("sensors"), raw("vehicle", 0x110, steering(1, 5), 8, 0)) == ()
    assert core.handle(key, m.GnssTime(week=1, tow_ns=0, leap_s=18, source="can")) == ()
    d, c = core.details(), core.counts
    assert (d["can.unknown_id"], d["can.wrong_dlc"], d["can.out_of_range"], d["can.checksum"]) == (1, 1, 1, 1)
    assert (d["can.counter_gap"], d["can.frames_lost"], d["can.counter_repeat"]) == (1, 3, 2)
    assert (c["unsynced"], c["rejected.bus_mismatch"], c["rejected.wrong_type"]) == (2, 1, 1)


def command(message: str, signals: dict, bus: str = "vehicle") -> m.CanCommand:
    return m.CanCommand(bus=bus, message=message, signals=signals)


def test_commands_allow_list_exact_bytes_and_refusals():
    cfg = config(**{"services.gateway.command_allow_list": ["DV_Steer"]})
    core = build_core(GatewaySettings.from_config(cfg))
    key = keys.CAN_COMMAND.key("vehicle")
    out = [*core.handle(key, command("DV_Steer", {"DV_Steer_AngleReq": -5.0})),
           *core.handle(key, command("DV_Steer", {"DV_Steer_AngleReq": 12.34}))]
    assert [k for k, _ in out] == [keys.CAN_TX.key("vehicle")] * 2  # the frames to write, returned: the node writes
    sent = [f for _, f in out]
    # -5.00 deg = -500 = 0xFE0C LE, counter 0, CRC-8/J1850 over 81 01 0C FE 00
    assert [(f.bus, f.arbitration_id, f.data) for f in sent[:1]] == [
        ("vehicle", 0x181, bytes([0x0C, 0xFE, 0x00, frame_crc(0x181, False, bytes([0x0C, 0xFE, 0x00, 0]), 3)]))]
    assert sent[1].data[:3] == (1234).to_bytes(2, "little") + b"\x01"  # the rolling counter advanced
    refused = [
        (key, command("DV_Throttle", {"DV_Throttle_Req": 50.0}), "not_allowed"),
        (key, command("DV_Steer", {"DV_Steer_AngleReq": 40.0}), "bad_signals"),
        (key, command("DV_Steer", {}), "bad_signals"),
        (key, command("Nope", {}), "unknown_message"),
        (keys.CAN_COMMAND.key("sensors"), command("DV_Steer", {"DV_Steer_AngleReq": 1.0}), "bus_mismatch"),
        (keys.CAN_COMMAND.key("nobus"), command("DV_Steer", {}, bus="nobus"), "unknown_bus"),
    ]
    for k, cmd, _ in refused:
        assert core.handle(k, cmd) == ()
    assert core.counts["command.encoded"] == 2
    for _, _, reason in refused:
        assert core.counts[f"rejected.command.{reason}"] >= 1
    assert core.counts["rejected"] == len(refused)
    assert core.details()["command.refused.not_allowed"] == 1.0


class _Port:
    def __init__(self, ok: bool) -> None:
        self.ok, self.frames = ok, []

    def send(self, frame: m.CanFrame) -> bool:
        self.frames.append(frame)
        return self.ok


def test_bus_writers_sink_routes_by_bus_and_config_errors():
    vehicle, sensors = _Port(True), _Port(False)
    writers = BusWriters({"vehicle": vehicle, "sensors": sensors})  # type: ignore[dict-item]
    assert isinstance(writers, Sink) and writers.stream is keys.CAN_TX
    cfg = config(**{"services.gateway.command_allow_list": {"vehicle": ["DV_Brake"]}})
    core = build_core(GatewaySettings.from_config(cfg))
    [(k, frame)] = core.handle(keys.CAN_COMMAND.key("vehicle"), command("DV_Brake", {"DV_Brake_Req": 10.0}))
    assert writers.write(k, frame) and vehicle.frames == [frame] and not sensors.frames
    assert not writers.write(k, dataclasses.replace(frame, bus="sensors"))  # that port's send failed
    assert not writers.write(k, dataclasses.replace(frame, bus="nobus"))  # no such port
    with pytest.raises(GatewayConfigError, match="command_allow_list"):
        build_core(GatewaySettings.from_config(config(**{"services.gateway.command_allow_list": ["DV_Warp"]})))
    with pytest.raises(GatewayConfigError, match="latency_ms"):
        GatewaySettings.from_config(config(**{"services.gateway.streams.wheels.latency_ms": "fast"}))
    bad = config(**{"services.gateway.streams.wheels.signals.fl": "WheelSpeed_XX"})
    with pytest.raises(GatewayConfigError, match="WheelSpeed_XX"):
        build_core(GatewaySettings.from_config(bad))


def test_mapping_is_configuration():
    """Swap the front wheels and give steering its own latency in config alone."""
    cfg = config(**{"services.gateway.streams.wheels.signals.fl": "WheelSpeed_FR",
                    "services.gateway.streams.wheels.signals.fr": "WheelSpeed_FL",
                    "services.gateway.streams.steering.latency_ms": 1.2})
    settings = GatewaySettings.from_config(cfg)
    assert settings.latency_ns == {"steering": 1_200_000}
    d = Drive(seconds=3.2)
    core = build_core(settings)
    base = build_core(GatewaySettings.from_config(config()))
    frames = can_frames(d.frames)
    outs = [o for k, f in frames for o in core.handle(k, f)]
    ref = [o for k, f in frames for o in base.handle(k, f)]
    w, w0 = ([msg for k, msg in o if k == keys.WHEELS.key()] for o in (outs, ref))
    assert w and np.array_equal(w[-1].omega[[1, 0, 2, 3]], w0[-1].omega)
    s, s0 = ([msg for k, msg in o if k == keys.STEERING.key()] for o in (outs, ref))
    assert s0[-1].header.stamp - s[-1].header.stamp == 1_000_000


def test_harness_byte_identical_twice():
    d = Drive(seconds=3.5, seed=3)
    recs = []
    for i, (key, f) in enumerate(can_frames(d.frames)):
        recs.append(Record(key, encode(f, key), f.header.stamp, i * 1000, f.header.seq))

    def once() -> list[tuple]:
        core = build_core(GatewaySettings.from_config(config()))
        return [(r.key, r.payload, r.stamp, r.log_time, r.seq) for r in drive(core, recs)]

    a, b = once(), once()
    assert a == b and len(a) > 500
    first = next(r for r in a if r[0] == keys.CORREVIT.key())
    assert decode(first[0], first[1]).header.stamp >= SIM_EPOCH_NS + 2 * NS_PER_S - 10**6


def test_command_method_is_pure():
    core = build_core(GatewaySettings.from_config(config(**{"services.gateway.command_allow_list": ["DV_Status"]})))
    f = core.command(m.CanCommand(header=Header(5, 0, ""), bus="vehicle", message="DV_Status",
                                  signals={"DV_AS_State": 3}))
    assert f is not None and (f.arbitration_id, f.dlc, f.header.stamp, f.data[:2]) == (0x190, 3, 5, b"\x03\x00")
    assert core.command(m.CanCommand(bus="vehicle", message="DV_Steer", signals={})) is None


def test_a_restarted_gateway_continues_from_the_stored_clock_fit(run, tmp_path):
    """Killed at 4 s and back 0.3 s later: with the fit the first one stored (through the service's state file),
    the new core publishes from its first frame with the same stamps; a stale fit is refused (cold sync)."""
    d, _, _ = run
    frames = can_frames(d.frames)
    kill, back = SIM_EPOCH_NS + 4 * NS_PER_S, SIM_EPOCH_NS + round(4.3 * NS_PER_S)
    before = [(k, f) for k, f in frames if f.rx_time_ns + OFFSET_NS < kill]
    after = [(k, f) for k, f in frames if f.rx_time_ns + OFFSET_NS >= back]
    first = build_core(GatewaySettings.from_config(config()))
    for k, f in before:
        first.handle(k, f)
    path = tmp_path / "gateway_clock.json"
    ClockStateSaver(first, path).save()
    state = load_clock_state(path)
    assert state is not None and len(state["samples"]) == 4 and json.loads(path.read_text()) == state
    restarted = build_core(GatewaySettings.from_config(config()))
    restarted.restore_clock(state)
    outs = [(k, msg) for key, f in after for k, msg in restarted.handle(key, f) if k in KIND_OF_KEY]
    assert restarted.counts["unsynced"] == 0 and restarted.details()["clock.restored"] == 1.0
    sensor_after = [(k, f) for k, f in after if f.arbitration_id != 0x010]
    assert outs and outs[0][1].header.stamp < back + 20_000_000  # the first sensor frame after the restart
    # the same stamps as the undisturbed core's within the fit's noise
    ref = build_core(GatewaySettings.from_config(config()))
    want = {}
    for key, f in frames:
        for k, msg in ref.handle(key, f):
            if k in KIND_OF_KEY and msg.header.stamp >= back:
                want.setdefault(k, []).append(msg.header.stamp)
    got = {}
    for k, msg in outs:
        got.setdefault(k, []).append(msg.header.stamp)
    for k, stamps in want.items():
        n = min(len(stamps), len(got[k]))
        assert n > 100 and np.abs(np.array(got[k][-n:]) - np.array(stamps[-n:])).max() < 200_000, k
    # the same fit, too old for the receive clock: refused, and the core syncs from new pulses
    cold = build_core(GatewaySettings.from_config(config()))
    stale = {**state, "samples": [[rx - 60 * NS_PER_S, g - 60 * NS_PER_S] for rx, g in state["samples"]]}
    cold.restore_clock(stale)
    cold_outs = [k for key, f in sensor_after[:50] for k, _ in cold.handle(key, f) if k in KIND_OF_KEY]
    assert cold.details()["clock.restore_stale"] == 1.0 and cold_outs == [] and cold.counts["unsynced"] > 20
