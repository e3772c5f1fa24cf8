"""Fixtures for the Ouster tests: the real OS1-64 capture (one LEGACY 1024x10 frame) and its metadata."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from ouster_fixtures import FULL_JSON, PCAP, REDUCED_JSON

from services.lidar.ouster_meta import SensorInfo
from services.lidar.pcap import decode_pcap


@pytest.fixture(scope="session")
def reduced_info() -> SensorInfo:
    return SensorInfo.from_json(REDUCED_JSON.read_text())


@pytest.fixture(scope="session")
def full_info() -> SensorInfo:
    return SensorInfo.from_json(FULL_JSON.read_text())


@pytest.fixture(scope="session")
def real_decode():
    return decode_pcap(PCAP, REDUCED_JSON)


@pytest.fixture(scope="session")
def raw_records() -> list[tuple[int, bytes]]:
    """(timestamp_ns, Ethernet frame) of every record, parsed here with struct, independent of pcap.py."""
    data = PCAP.read_bytes()
    assert struct.unpack("<I", data[:4])[0] == 0xA1B2C3D4
    out, off = [], 24
    while off < len(data):
        sec, usec, incl, _ = struct.unpack("<IIII", data[off:off + 16])
        out.append((sec * 10**9 + usec * 1000, data[off + 16:off + 16 + incl]))
        off += 16 + incl
    return out


@pytest.fixture(scope="session")
def raw_lidar_columns(raw_records) -> np.ndarray:
    """All LEGACY columns of the capture, parsed with an independent plain numpy dtype (no offsets table)."""
    px = np.dtype([("w", "<u4"), ("refl", "<u2"), ("sig", "<u2"), ("nir", "<u2"), ("pad", "<u2")])
    col = np.dtype([("ts", "<u8"), ("mid", "<u2"), ("fid", "<u2"), ("enc", "<u4"), ("px", px, (64,)),
                    ("status", "<u4")])
    payloads = [frame[42:] for _, frame in raw_records if len(frame) - 42 == 12608]
    return np.concatenate([np.frombuffer(p, col) for p in payloads])
