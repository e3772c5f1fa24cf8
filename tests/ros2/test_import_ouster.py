"""`fsd import ros2` of ouster-ros's raw topics: a bag of the real OS1-64 capture's packets
(ouster_sensor_msgs/PacketMsg) and its metadata (std_msgs/String, as ouster-ros latches it) becomes the raw
Ouster keys, byte for byte, and the lidar core makes the same scan and cones from it as from the pcap."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from schemas import Header, decode, encode, keys
from schemas import messages as m
from services.common.record import Record
from services.common.timebase import unix_to_gps_ns
from services.lidar.core import LidarCore
from services.lidar.odometry import OdometryParams
from services.lidar.pcap import PcapReader
from services.lidar.settings import from_config
from services.recorder.mcap_io import read_records
from services.ros2 import mapfile
from services.ros2 import types as t
from services.ros2.bag_import import import_bag
from services.runtime.carconfig import load
from services.runtime.harness import drive
from tests.data_paths import OUSTER_DATA

PCAP = OUSTER_DATA / "OS-1-64_1024x10_fw20.pcap"
META = OUSTER_DATA / "OS-1-64_sensor_config_reduced.json"
LIDAR_PORT = 7502
OUSTER_MAP = """
[topics."/ouster/lidar_packets"]
sensor = "ouster_lidar"
[topics."/ouster/imu_packets"]
sensor = "ouster_imu"
[topics."/ouster/metadata"]
sensor = "ouster_metadata"
"""


def _datagrams() -> list:
    with open(PCAP, "rb") as f:
        return list(PcapReader(f))


def _write_bag(path: Path, dgs: list, metadata: str) -> None:
    store = t.store()
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        meta = w.add_connection("/ouster/metadata", t.STRING, typestore=store)
        lidar = w.add_connection("/ouster/lidar_packets", t.OUSTER_PACKET, typestore=store)
        imu = w.add_connection("/ouster/imu_packets", t.OUSTER_PACKET, typestore=store)
        w.write(meta, dgs[0].timestamp_ns - 1, store.serialize_cdr(t.new(t.STRING, data=metadata), t.STRING))
        for dg in dgs:
            msg = t.new(t.OUSTER_PACKET, buf=np.frombuffer(dg.payload, np.uint8))
            w.write(lidar if dg.dst_port == LIDAR_PORT else imu, dg.timestamp_ns,
                    store.serialize_cdr(msg, t.OUSTER_PACKET))


def _cones(records: list[Record]) -> tuple[LidarCore, list, m.PointCloud]:
    cfg = load()
    core = LidarCore(from_config(cfg, odometry=OdometryParams(), motion="none"))
    out = list(drive(core, records))
    cones = [decode(r.key, r.payload) for r in out if r.key == keys.CONES.key()]
    obstacles = next(decode(r.key, r.payload) for r in out if r.key == keys.LIDAR_OBSTACLES.key())
    return core, cones, obstacles


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    d = tmp_path_factory.mktemp("ouster_bag")
    dgs = _datagrams()
    _write_bag(d / "bag", dgs, META.read_text())
    (d / "map.toml").write_text(OUSTER_MAP)
    res = import_bag(d / "bag", mapfile.load(d / "map.toml"), d / "run.mcap")
    return dgs, res, list(read_records(d / "run.mcap"))


def test_packets_become_the_raw_ouster_keys_byte_for_byte(imported):
    dgs, res, back = imported
    assert not res.rejected and not res.empty
    lidar = [decode(r.key, r.payload) for r in back if r.key == keys.RAW_OUSTER_LIDAR.key()]
    imu = [decode(r.key, r.payload) for r in back if r.key == keys.RAW_OUSTER_IMU.key()]
    src_lidar = [dg for dg in dgs if dg.dst_port == LIDAR_PORT]
    src_imu = [dg for dg in dgs if dg.dst_port != LIDAR_PORT]
    assert len(lidar) == len(src_lidar) > 60 and len(imu) == len(src_imu)
    for a, b in zip(src_lidar, lidar, strict=True):
        assert b.data == a.payload and b.rx_time_ns == unix_to_gps_ns(a.timestamp_ns) == b.header.stamp
    (meta,) = [decode(r.key, r.payload) for r in back if r.key == keys.RAW_OUSTER_META.key()]
    assert meta.json == META.read_text()


def test_the_lidar_makes_the_same_scan_from_the_import_as_from_the_pcap(imported):
    dgs, _, back = imported
    core_bag, cones_bag, obst_bag = _cones(back)
    direct = [Record(keys.RAW_OUSTER_META.key(), encode(m.SensorMetadata(header=Header(dgs[0].timestamp_ns),
                                                                         source="file", json=META.read_text()),
                                                        keys.RAW_OUSTER_META.key()), 0, 0, 0)]
    for i, dg in enumerate(dgs):
        key = keys.RAW_OUSTER_LIDAR.key() if dg.dst_port == LIDAR_PORT else keys.RAW_OUSTER_IMU.key()
        stamp = unix_to_gps_ns(dg.timestamp_ns)
        msg = m.RawPacket(header=Header(stamp), source="pcap", data=dg.payload, rx_time_ns=stamp)
        direct.append(Record(key, encode(msg, key), stamp, stamp, i))
    _, cones_pcap, obst_pcap = _cones(direct)
    assert core_bag.details()["scan.scans"] == 1 and core_bag.counts["rejected"] == 0
    assert len(cones_bag) == len(cones_pcap) == 1
    assert len(obst_bag.xyz) == len(obst_pcap.xyz) > 1000  # a real scene: walls, people, cars
    np.testing.assert_array_equal(obst_bag.xyz, obst_pcap.xyz)


@pytest.mark.parametrize("metadata, problem", [("not json", "not JSON"), ("[1, 2]", "not a JSON object")])
def test_bad_metadata_is_one_line(tmp_path, metadata, problem):
    _write_bag(tmp_path / "bag", _datagrams()[:2], metadata)
    (tmp_path / "map.toml").write_text(OUSTER_MAP)
    with pytest.raises(mapfile.MapError, match=f"/ouster/metadata: none of its 1 messages converted: .*{problem}"):
        import_bag(tmp_path / "bag", mapfile.load(tmp_path / "map.toml"), tmp_path / "run.mcap")
