"""Scan assembly from synthetic packets: complete frames, missing / duplicate / stale packets, wrap, restart."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.lidar.ouster_meta import nominal_sensor_info
from services.lidar.ouster_packets import PacketFormat, decode_lidar_packet, encode_lidar_packet
from services.lidar.ouster_scan import LidarScan, ScanAssembler

H, W, C = 64, 1024, 16
INFO = nominal_sensor_info()


def _frame(frame_id: int, seed: int, profile: str = "LEGACY", valid: np.ndarray | None = None) -> tuple[list, dict]:
    """64 encoded packets of one frame and the (H, W) truth they carry."""
    fmt = PacketFormat.for_profile(profile)
    rng = np.random.default_rng(seed)
    truth = {
        "range": rng.integers(0, 20_000, (H, W)) // 8 * 8,
        "reflectivity": rng.integers(0, 256, (H, W)),
        "signal": rng.integers(0, 4000, (H, W)),
        "near_ir": rng.integers(0, 256, (H, W)) * 16,
        "timestamp": 5 * 10**9 + frame_id * 100_000_000 + np.arange(W) * 97_656,
    }
    packets = []
    for p in range(W // C):
        sl = slice(p * C, (p + 1) * C)
        packets.append(encode_lidar_packet(
            fmt, frame_id=frame_id, timestamps=truth["timestamp"][sl], measurement_ids=np.arange(W)[sl],
            range_mm=truth["range"][:, sl], reflectivity=truth["reflectivity"][:, sl],
            signal=truth["signal"][:, sl], near_ir=truth["near_ir"][:, sl],
            valid=None if valid is None else valid[sl]))
    return [decode_lidar_packet(b, fmt) for b in packets], truth


def _feed(asm: ScanAssembler, blocks: list) -> list[LidarScan]:
    out = []
    for b in blocks:
        out += asm.add(b)
    return out


@pytest.mark.parametrize("profile", ["LEGACY", "RNG19_RFL8_SIG16_NIR16", "RNG15_RFL8_NIR8"])
def test_complete_frame_is_emitted_by_next_frame(profile: str) -> None:
    info = dataclasses.replace(INFO, udp_profile_lidar=profile)
    asm = ScanAssembler(info)
    blocks5, truth = _frame(5, 1, profile)
    blocks6, _ = _frame(6, 2, profile)
    assert _feed(asm, blocks5) == []
    done = asm.add(blocks6[0])
    assert len(done) == 1
    scan = done[0]
    assert scan.frame_id == 5 and scan.complete and scan.missing_columns == 0
    np.testing.assert_array_equal(scan.range, truth["range"])
    np.testing.assert_array_equal(scan.reflectivity, truth["reflectivity"])
    np.testing.assert_array_equal(scan.near_ir, truth["near_ir"])
    np.testing.assert_array_equal(scan.timestamp, truth["timestamp"])
    if profile != "RNG15_RFL8_NIR8":
        np.testing.assert_array_equal(scan.signal, truth["signal"])
    else:
        assert not scan.signal.any()
    np.testing.assert_array_equal(scan.encoder, np.arange(W) * 88)
    assert scan.first_timestamp_ns == truth["timestamp"][0]
    assert asm.counters["scans"] == 1 and asm.counters["packets"] == 65 and asm.counters["missing_columns"] == 0
    last = asm.flush()
    assert last is not None and last.frame_id == 6 and last.missing_columns == W - C
    assert asm.counters["incomplete_scans"] == 1 and asm.flush() is None


def test_shuffled_packets_still_complete() -> None:
    blocks, truth = _frame(10, 3)
    order = np.random.default_rng(0).permutation(len(blocks))
    asm = ScanAssembler(INFO)
    _feed(asm, [blocks[i] for i in order])
    scan = asm.flush()
    assert scan is not None and scan.complete
    np.testing.assert_array_equal(scan.range, truth["range"])


def test_missing_packet_leaves_invalid_zero_columns() -> None:
    blocks, truth = _frame(10, 4)
    asm = ScanAssembler(INFO)
    _feed(asm, blocks[:10] + blocks[11:])
    scan = asm.flush()
    assert scan is not None and not scan.complete
    assert scan.missing_columns == 16 and asm.counters["missing_columns"] == 16
    assert asm.counters["incomplete_scans"] == 1
    assert np.flatnonzero(~scan.valid).tolist() == list(range(160, 176))
    assert not scan.range[:, 160:176].any() and not scan.timestamp[160:176].any()
    np.testing.assert_array_equal(scan.range[:, 176:], truth["range"][:, 176:])


def test_duplicate_packet_ignored_and_counted() -> None:
    blocks, truth = _frame(10, 5)
    other, _ = _frame(10, 6)  # same columns, different data: must not overwrite
    asm = ScanAssembler(INFO)
    _feed(asm, [*blocks[:4], blocks[3], other[2], *blocks[4:]])
    scan = asm.flush()
    assert scan is not None and scan.complete
    np.testing.assert_array_equal(scan.range, truth["range"])
    assert asm.counters["duplicate_packets"] == 2 and asm.counters["duplicate_columns"] == 32


def test_stale_packet_dropped() -> None:
    b10, _ = _frame(10, 7)
    b11, t11 = _frame(11, 8)
    asm = ScanAssembler(INFO)
    done = _feed(asm, [*b10, b11[0], b10[5], *b11[1:]])
    assert [s.frame_id for s in done] == [10]
    assert asm.counters["stale_packets"] == 1
    scan = asm.flush()
    assert scan is not None and scan.frame_id == 11 and scan.complete
    np.testing.assert_array_equal(scan.range, t11["range"])


def test_frame_id_wraps() -> None:
    a, _ = _frame(65535, 9)
    b, _ = _frame(0, 10)
    asm = ScanAssembler(INFO)
    done = _feed(asm, a + b)
    assert [s.frame_id for s in done] == [65535]
    assert asm.counters["stale_packets"] == 0 and asm.counters["frame_restarts"] == 0


def test_restart_far_behind_starts_new_scan() -> None:
    a, _ = _frame(1000, 11)
    b, _ = _frame(3, 12)
    asm = ScanAssembler(INFO)
    done = _feed(asm, a + b)
    assert [s.frame_id for s in done] == [1000]
    assert asm.counters["frame_restarts"] == 1
    scan = asm.flush()
    assert scan is not None and scan.frame_id == 3 and scan.complete


def test_invalid_columns_counted_and_missing() -> None:
    valid = np.ones(W, bool)
    valid[[0, 17, 500, 1023]] = False
    blocks, _ = _frame(2, 13, valid=valid)
    asm = ScanAssembler(INFO)
    _feed(asm, blocks)
    scan = asm.flush()
    assert scan is not None
    assert asm.counters["invalid_columns"] == 4 and scan.missing_columns == 4
    assert np.flatnonzero(~scan.valid).tolist() == [0, 17, 500, 1023]


def test_all_invalid_packet_is_not_a_duplicate() -> None:
    blocks, _ = _frame(2, 14, valid=np.zeros(W, bool))
    asm = ScanAssembler(INFO)
    _feed(asm, blocks[:3])
    assert asm.counters["invalid_columns"] == 48 and asm.counters["duplicate_packets"] == 0


def test_measurement_id_out_of_range_counted() -> None:
    fmt = PacketFormat.for_profile("LEGACY")
    buf = encode_lidar_packet(fmt, frame_id=1, timestamps=np.arange(C), measurement_ids=np.arange(1020, 1036),
                              range_mm=np.full((H, C), 777), reflectivity=np.zeros((H, C)))
    asm = ScanAssembler(INFO)
    asm.add(decode_lidar_packet(buf, fmt))
    scan = asm.flush()
    assert scan is not None
    assert asm.counters["bad_measurement_id"] == 12
    assert np.flatnonzero(scan.valid).tolist() == [1020, 1021, 1022, 1023]
    assert (scan.range[:, 1020:] == 777).all()


def test_crc_error_block_dropped() -> None:
    blocks, _ = _frame(3, 15)
    asm = ScanAssembler(INFO)
    asm.add(dataclasses.replace(blocks[0], crc_ok=False))
    assert asm.counters["crc_errors"] == 1 and asm.flush() is None


def test_column_window_limits_missing_count() -> None:
    info = dataclasses.replace(INFO, column_window=(0, 511))
    valid = np.arange(W) <= 511
    blocks, _ = _frame(4, 16, valid=valid)
    asm = ScanAssembler(info)
    _feed(asm, blocks)
    scan = asm.flush()
    assert scan is not None and scan.valid.sum() == 512 and scan.complete and scan.missing_columns == 0
    assert asm.counters["missing_columns"] == 0 and asm.counters["incomplete_scans"] == 0


def test_wrapping_column_window_mask() -> None:
    info = dataclasses.replace(INFO, column_window=(1000, 20))
    mask = info.window_mask()
    assert mask.sum() == 24 + 21 and mask[1000] and mask[0] and mask[20] and not mask[21]
