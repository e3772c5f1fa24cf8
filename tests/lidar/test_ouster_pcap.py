"""The real OS1-64 capture end to end, plus the pcap reader on rewritten variants of it (byte order, ns stamps,
pcapng, IPv4 fragments) and on broken files."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
import pytest
from ouster_fixtures import PCAP

from services.lidar.ouster_meta import nominal_sensor_info
from services.lidar.ouster_packets import decode_imu_packet
from services.lidar.ouster_xyz import XyzLut
from services.lidar.pcap import PcapError, PcapReader, decode_pcap, read_udp, save_npz

# --- the real capture --------------------------------------------------------------------------------------


def test_reader_finds_all_datagrams(raw_records) -> None:
    dgrams, stats = read_udp(PCAP)
    assert len(dgrams) == len(raw_records) == 75
    lidar = [d for d in dgrams if d.dst_port == 7502]
    imu = [d for d in dgrams if d.dst_port == 7503]
    assert len(lidar) == 64 and {len(d.payload) for d in lidar} == {12608}
    assert len(imu) == 11 and {len(d.payload) for d in imu} == {48}
    assert all(d.src_port == d.dst_port for d in dgrams)
    assert [d.timestamp_ns for d in dgrams] == [ts for ts, _ in raw_records]
    assert [d.payload for d in dgrams] == [frame[42:] for _, frame in raw_records]
    assert stats == {"frames": 75, "udp": 75}


def test_real_capture_is_one_complete_frame(real_decode, raw_lidar_columns) -> None:
    scans, summary = real_decode
    assert summary["frames"] == 1 and summary["complete_frames"] == 1
    assert summary["packets"] == 64 and summary["imu_packets"] == 11 and summary["rejected"] == 0
    assert summary["assembler"]["missing_columns"] == 0 and summary["assembler"]["duplicate_packets"] == 0
    scan = scans[0]
    raw = raw_lidar_columns
    assert len(set(raw["fid"].tolist())) == 1  # every column carries the same frame id ...
    assert scan.frame_id == int(raw["fid"][0])  # ... and the scan has it
    assert sorted(raw["mid"].tolist()) == list(range(1024))  # each measurement id exactly once
    assert scan.valid.all() and (scan.status == 0xFFFFFFFF).all()
    np.testing.assert_array_equal(scan.encoder, 88 * np.arange(1024))
    order = np.argsort(raw["mid"])
    np.testing.assert_array_equal(scan.range, (raw["px"]["w"][order] & 0xFFFFF).T)
    np.testing.assert_array_equal(scan.reflectivity, raw["px"]["refl"][order].T)
    np.testing.assert_array_equal(scan.signal, raw["px"]["sig"][order].T)
    np.testing.assert_array_equal(scan.near_ir, raw["px"]["nir"][order].T)
    # column timestamps: increasing, 100 ms / 1024 apart (10 Hz)
    dt = np.diff(scan.timestamp.astype(np.int64))
    assert (dt > 0).all()
    assert abs(np.median(dt) - 1e8 / 1024) < 2_000
    assert abs(int(scan.timestamp[-1] - scan.timestamp[0]) - 1e8 * 1023 / 1024) < 1e6


def test_real_geometry(real_decode, reduced_info) -> None:
    scan = real_decode[0][0]
    hit = scan.range > 0
    xyz = XyzLut(reduced_info).xyz(scan.range)
    pts = xyz[hit]
    dist = np.linalg.norm(pts, axis=1)
    assert 0.2 < hit.mean() < 0.35  # an indoor scene: about a quarter of the pixels return
    assert np.mean((dist > 0.5) & (dist < 120)) > 0.999
    assert 1.0 < np.median(dist) < 4.0 and dist.max() < 120
    assert np.all(np.all(xyz[~hit] == 0, axis=-1))
    # points agree with their beam: azimuth in the sensor frame = pi - 2 pi c / W - azimuth offset
    # (lidar frame turned 180 deg), within the 12 mm beam-origin parallax
    u, c = np.nonzero(hit & (scan.range > 2000))
    expect = np.pi - 2 * np.pi * c / 1024 - np.radians(np.array(reduced_info.beam_azimuth_angles)[u])
    got = np.arctan2(xyz[u, c, 1], xyz[u, c, 0])
    assert np.abs(np.angle(np.exp(1j * (got - expect)))).max() < np.radians(0.5)
    # upper beams see above the sensor, lower beams below it
    alt = np.array(reduced_info.beam_altitude_angles)[:, None] + 0 * scan.range
    far = hit & (scan.range > 1000)
    assert np.all(xyz[far & (alt > 2), 2] > 0.036) and np.all(xyz[far & (alt < -2), 2] < 0.036)
    assert pts[:, 2].min() > -1.9 and np.percentile(pts[:, 2], 99) < 3.2  # nothing below 1.9 m under it


def _best_vertical_wall(pts: np.ndarray, tol: float = 0.03, iters: int = 1500) -> tuple[int, float]:
    """Seeded RANSAC for a vertical plane in the top view: (inlier count, distance from the sensor)."""
    rng = np.random.default_rng(0)
    xy = pts[:, :2]
    best = (0, 0.0)
    for _ in range(iters):
        i, j = rng.choice(len(xy), 2, replace=False)
        d = xy[j] - xy[i]
        length = float(np.hypot(*d))
        if length < 0.3:
            continue
        normal = np.array([-d[1], d[0]]) / length
        count = int(np.sum(np.abs((xy - xy[i]) @ normal) < tol))
        if count > best[0]:
            best = (count, abs(float(xy[i] @ normal)))
    return best


def test_real_scene_has_a_sharp_wall(real_decode, reduced_info) -> None:
    """The capture shows a wall about 1.2 m from the sensor; with the calibrated beam azimuths it is a thin
    plane, with the azimuth sign flipped it smears (a check of the LUT convention on real data)."""
    import dataclasses

    scan = real_decode[0][0]

    def wall(info) -> tuple[int, float]:
        pts = XyzLut(info).xyz(scan.range)[scan.range > 500]
        return _best_vertical_wall(pts)

    count, distance = wall(reduced_info)
    assert count > 2500 and 1.0 < distance < 1.4
    flipped = dataclasses.replace(reduced_info, beam_azimuth_angles=tuple(-a for a in reduced_info.beam_azimuth_angles))
    assert wall(flipped)[0] < 0.85 * count


def test_real_imu_packets(raw_records) -> None:
    payloads = [frame[42:] for _, frame in raw_records if len(frame) - 42 == 48]
    samples = [decode_imu_packet(p) for p in payloads]
    for p, s in zip(payloads, samples, strict=True):
        raw = struct.unpack("<QQQ6f", p)
        assert (s.sys_timestamp_ns, s.accel_timestamp_ns, s.gyro_timestamp_ns) == raw[:3]
        np.testing.assert_allclose(s.accel, np.array(raw[3:6]) * 9.80665, rtol=1e-12)
        np.testing.assert_allclose(s.gyro, np.radians(raw[6:9]), rtol=1e-12)
    acc = np.array([s.accel for s in samples])
    norm = np.linalg.norm(acc, axis=1)
    assert abs(norm.mean() - 9.81) < 0.05 and np.all(np.abs(norm - 9.81) < 0.3)  # at rest, noisy
    assert np.all(acc[:, 2] > 9.6)  # upright: gravity reaction along +z
    assert np.all(np.abs(np.array([s.gyro for s in samples])) < np.radians(2))  # bias only
    sys_ts = np.array([s.sys_timestamp_ns for s in samples])
    np.testing.assert_array_equal(np.diff(sys_ts), 10_000_000)  # 100 Hz


def test_metadata_mismatch_rejects_without_crash(tmp_path: Path) -> None:
    meta = tmp_path / "rng19.json"
    meta.write_text(nominal_sensor_info(udp_profile_lidar="RNG19_RFL8_SIG16_NIR16").to_json())
    scans, summary = decode_pcap(PCAP, meta)
    assert scans == [] and summary["rejected"] == 64 and summary["imu_packets"] == 11


def test_save_npz(real_decode, reduced_info, tmp_path: Path) -> None:
    scans, _ = real_decode
    lut = XyzLut(reduced_info)
    path = tmp_path / "frames.npz"
    save_npz(scans, lut, path)
    with np.load(path) as z:
        assert int(z["n_frames"]) == 1 and int(z["frame0_frame_id"]) == scans[0].frame_id
        np.testing.assert_array_equal(z["frame0_range"], scans[0].range)
        np.testing.assert_array_equal(z["frame0_reflectivity"], scans[0].reflectivity)
        np.testing.assert_array_equal(z["frame0_signal"], scans[0].signal)
        np.testing.assert_array_equal(z["frame0_near_ir"], scans[0].near_ir)
        np.testing.assert_array_equal(z["frame0_timestamp"], scans[0].timestamp)
        xyz = z["frame0_xyz"]
        assert xyz.shape == (64, 1024, 3) and xyz.dtype == np.float32
        np.testing.assert_allclose(xyz, lut.xyz(scans[0].range), atol=1e-5)
        assert np.all(xyz[scans[0].range == 0] == 0)


# --- rewritten captures ------------------------------------------------------------------------------------


def _ip_fragments(frame: bytes, mtu_payload: int) -> list[bytes]:
    """Split the IPv4 datagram of an Ethernet frame into fragments (payload chunks multiple of 8)."""
    eth, ip = frame[:14], frame[14:]
    ihl = (ip[0] & 0xF) * 4
    header, body = bytearray(ip[:ihl]), ip[ihl:]
    out = []
    for off in range(0, len(body), mtu_payload):
        chunk = body[off:off + mtu_payload]
        more = off + mtu_payload < len(body)
        struct.pack_into(">HHH", header, 2, ihl + len(chunk), struct.unpack(">H", ip[4:6])[0],
                         (0x2000 if more else 0) | off // 8)
        out.append(eth + bytes(header) + chunk)
    return out


def _classic(records: list[tuple[int, bytes]], order: str = "<", ns: bool = False, link: int = 1) -> bytes:
    magic = 0xA1B23C4D if ns else 0xA1B2C3D4
    out = [struct.pack(order + "IHHiIII", magic, 2, 4, 0, 0, 65535, link)]
    for ts, frame in records:
        frac = ts % 10**9 if ns else ts % 10**9 // 1000
        out.append(struct.pack(order + "IIII", ts // 10**9, frac, len(frame), len(frame)) + frame)
    return b"".join(out)


def _pcapng(records: list[tuple[int, bytes]], tsresol: int = 9) -> bytes:
    def block(btype: int, body: bytes) -> bytes:
        body += b"\0" * (-len(body) % 4)
        n = len(body) + 12
        return struct.pack("<II", btype, n) + body + struct.pack("<I", n)

    shb = block(0x0A0D0D0A, struct.pack("<IHHq", 0x1A2B3C4D, 1, 0, -1))
    opts = struct.pack("<HHB3x", 9, 1, tsresol) + struct.pack("<HH", 0, 0)
    idb = block(1, struct.pack("<HHI", 1, 0, 65535) + opts)
    epbs = []
    for ts, frame in records:
        ticks = ts // 10 ** (9 - tsresol)
        epbs.append(block(6, struct.pack("<IIIII", 0, ticks >> 32, ticks & 0xFFFFFFFF, len(frame), len(frame))
                          + frame))
    comment = block(5, b"\0" * 8)  # an unknown block type in the middle is skipped
    return shb + idb + epbs[0] + comment + b"".join(epbs[1:])


def _datagrams(data: bytes) -> tuple[list, dict]:
    reader = PcapReader(io.BytesIO(data))
    return list(reader), dict(reader.stats)


@pytest.mark.parametrize("variant", ["big_endian", "nanoseconds", "pcapng_ns", "pcapng_us"])
def test_file_format_variants(raw_records, variant: str) -> None:
    data = {"big_endian": lambda: _classic(raw_records, ">"),
            "nanoseconds": lambda: _classic(raw_records, ns=True),
            "pcapng_ns": lambda: _pcapng(raw_records, 9),
            "pcapng_us": lambda: _pcapng(raw_records, 6)}[variant]()
    got, _ = _datagrams(data)
    ref, _ = read_udp(PCAP)
    assert got == ref


def test_fragmented_datagrams_reassembled(raw_records) -> None:
    records = []
    for ts, frame in raw_records:
        frags = _ip_fragments(frame, 1480) if len(frame) > 1500 else [frame]
        if len(frags) > 1:  # deliver the last fragment first and one fragment twice
            frags = [frags[-1], *frags[:-1], frags[1]]
        records += [(ts, f) for f in frags]
    got, stats = _datagrams(_classic(records))
    ref, _ = read_udp(PCAP)
    assert [(d.src_port, d.dst_port, d.payload) for d in got] == [(d.src_port, d.dst_port, d.payload) for d in ref]
    assert stats["reassembled"] == 64
    assert stats["fragments"] == 64 * (9 + 1)  # 12616 B of UDP in 1480 B pieces: 9 fragments, one repeated


def test_lost_fragment_drops_only_that_datagram(raw_records) -> None:
    records = []
    for k, (ts, frame) in enumerate(raw_records):
        frags = _ip_fragments(frame, 1480) if len(frame) > 1500 else [frame]
        if k == 0:
            frags = frags[:3] + frags[4:]
        records += [(ts, f) for f in frags]
    got, _ = _datagrams(_classic(records))
    assert len(got) == 74
    assert sum(len(d.payload) == 12608 for d in got) == 63


def test_other_links_and_traffic(raw_records) -> None:
    ts, frame = raw_records[1]  # an IMU datagram
    ip = frame[14:]
    vlan = frame[:12] + b"\x81\x00\x00\x05" + frame[12:]
    arp = frame[:12] + b"\x08\x06" + bytes(28)
    tcp = bytearray(frame)
    tcp[14 + 9] = 6
    got, stats = _datagrams(_classic([(ts, vlan), (ts, arp), (ts, bytes(tcp)), (ts, frame[:30])]))
    assert [len(d.payload) for d in got] == [48]
    assert stats["non_ipv4"] == 2 and stats["non_udp"] == 1
    raw_ip, _ = _datagrams(_classic([(ts, ip)], link=101))
    sll = b"\x00\x00\x03\x04\x00\x06" + bytes(8) + b"\x08\x00" + ip
    cooked, _ = _datagrams(_classic([(ts, sll)], link=113))
    assert raw_ip == cooked == got


def test_broken_files() -> None:
    with pytest.raises(PcapError):
        _datagrams(b"\x00\x01\x02\x03" + bytes(20))
    with pytest.raises(PcapError):
        _datagrams(b"\xd4\xc3")
    data = PCAP.read_bytes()
    got, stats = _datagrams(data[:24 + 16 + 12650 + 16 + 40])  # second record cut short
    assert len(got) == 1 and stats["truncated_records"] == 1
    got, stats = _datagrams(data[:24] + struct.pack("<IIII", 0, 0, 1 << 30, 1 << 30) + bytes(64))
    assert got == [] and stats["corrupt_records"] == 1
