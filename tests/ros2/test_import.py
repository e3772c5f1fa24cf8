"""`fsd import ros2`: the round trip C(B(recording)) gives back the IMU, GNSS and velocity samples; a bag built
here (as other teams' drivers write them) converts value by value; what cannot be mapped is one clear line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from schemas import decode, keys
from schemas.enums import GnssFixType
from services.cli.main import main
from services.common.timebase import unix_to_gps_ns
from services.recorder.mcap_io import read_records
from services.ros2 import mapfile
from services.ros2 import types as t
from services.ros2.bag_export import export_file
from services.ros2.bag_import import import_bag

ROUND_TRIP_MAP = """
[topics."/fsd/sensor/imu"]
sensor = "imu"
[topics."/fsd/sensor/gnss1"]
sensor = "gnss1"
[topics."/fsd/sensor/gnss2"]
sensor = "gnss2"
[topics."/fsd/ref/enu"]
sensor = "enu_ref"
[topics."/fsd/sensor/correvit"]
sensor = "correvit"
[topics."/fsd/truth/state"]
sensor = "truth"
"""


def _msgs(records, stream):
    return [decode(r.key, r.payload) for r in records if stream.matches(r.key)]


def _map(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "map.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module", params=["mcap", "sqlite3"])
def round_trip(request, drive_file, config, tmp_path_factory):
    d = tmp_path_factory.mktemp(f"rt_{request.param}")
    export_file(drive_file, d / "bag", config, storage=request.param)
    res = import_bag(d / "bag", mapfile.load(_map(d, ROUND_TRIP_MAP)), d / "run.mcap")
    return res, list(read_records(d / "run.mcap")), d / "run.mcap"


def test_round_trip_gives_the_same_samples(round_trip, drive):
    res, back, _ = round_trip
    assert not res.rejected and not res.empty and "/fsd/state" in res.unmapped
    for a, b in zip(_msgs(drive, keys.IMU), _msgs(back, keys.IMU), strict=True):
        assert a.header.stamp == b.header.stamp
        assert a.accel.tolist() == b.accel.tolist() and a.gyro.tolist() == b.gyro.tolist()
    for antenna in (1, 2):
        src = _msgs(drive, keys.GNSS_FIX)
        pairs = zip([g for g in src if g.antenna == antenna],
                    _msgs([r for r in back if r.key == keys.GNSS_FIX.key(antenna=antenna)], keys.GNSS_FIX), strict=True)
        for a, b in pairs:
            assert (a.header.stamp, a.antenna, a.fix, a.alt) == (b.header.stamp, b.antenna, b.fix, b.alt)
            assert b.lat == pytest.approx(a.lat, rel=1e-15) and b.lon == pytest.approx(a.lon, rel=1e-15)
            np.testing.assert_allclose(b.pos_std, a.pos_std, rtol=1e-15)
            np.testing.assert_allclose(b.enu, a.enu, atol=1e-6)  # the same origin: the same enu
    for a, b in zip(_msgs(drive, keys.CORREVIT), _msgs(back, keys.CORREVIT), strict=True):
        assert (a.header.stamp, a.vx, a.vy) == (b.header.stamp, b.vx, b.vy)
        assert b.speed == math.hypot(a.vx, a.vy) and b.angle == math.atan2(a.vy, a.vx)
    ref_a, ref_b = _msgs(drive, keys.ENU_REF)[0], _msgs(back, keys.ENU_REF)[0]
    assert (ref_b.lat, ref_b.lon) == pytest.approx((ref_a.lat, ref_a.lon), rel=1e-15)
    assert len(_msgs(back, keys.TRUTH_STATE)) == len(_msgs(drive, keys.TRUTH_STATE))


def test_process_and_eval_run_on_the_import(round_trip, tmp_path, capsys):
    _, back, path = round_trip
    out = tmp_path / "processed.mcap"
    assert main(["process", "estimator", str(path), "-o", str(out)]) == 0
    states = _msgs(list(read_records(out)), keys.STATE)
    assert len(states) > 300 and all(np.isfinite(s.x).all() for s in states)
    capsys.readouterr()
    assert main(["eval", str(path), "--no-smoother", "--quiet", "--json", str(tmp_path / "r.json")]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    # scored against the imported truth (3 s without the dual-antenna heading: poor); the scoring starts 0.5 s
    # after every input's first sample, the CAN streams' at ~2 s once the gateway's clock synced: ~100 states
    est = report["estimator"]
    assert est["samples"] >= 80 and math.isfinite(est["position_rmse_m"]) and est["position_rmse_m"] > 0.0
    assert est["messages"]["imu"]["received"] == len(_msgs(back, keys.IMU))
    assert est["messages"]["correvit"]["received"] == len(_msgs(back, keys.CORREVIT))


def _write_bag(path: Path, messages: list[tuple[str, str, int, object]]) -> None:
    store = t.store()
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for topic, msgtype, stamp, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=store)
            w.write(conns[topic], stamp, store.serialize_cdr(msg, msgtype))


def _fix(ns: int, status: int, cov_type: int = 0):
    return t.new(t.NAV_SAT_FIX, header=t.header(ns, "gps"), latitude=49.0, longitude=8.0, altitude=110.0,
                 status=t.new("sensor_msgs/msg/NavSatStatus", status=status, service=1),
                 position_covariance=np.array([4.0, 0, 0, 0, 9.0, 0, 0, 0, 16.0]), position_covariance_type=cov_type)


def _cloud(ns: int):
    """An organised 2 x 2 cloud as Ouster's driver writes it (float64 here), one empty return (NaN)."""
    dt = np.dtype({"names": ["x", "y", "z", "t", "reflectivity"], "formats": ["<f8", "<f8", "<f8", "<u4", "<u2"],
                   "offsets": [0, 8, 16, 24, 28], "itemsize": 32})
    rec = np.zeros(4, dt)
    rec["x"], rec["y"], rec["z"] = [1.0, np.nan, 3.0, 4.0], [0.5, 0.0, -0.5, 1.0], [0.1, 0.0, 0.2, 0.3]
    rec["t"], rec["reflectivity"] = [0, 25_000, 50_000, 75_000], [5, 6, 7, 8]
    fields = [t.new("sensor_msgs/msg/PointField", name=n, offset=o, datatype=d, count=1)
              for n, o, d in (("x", 0, 8), ("y", 8, 8), ("z", 16, 8), ("t", 24, 6), ("reflectivity", 28, 4))]
    return t.new(t.POINT_CLOUD2, header=t.header(ns, "os_sensor"), height=2, width=2, fields=fields,
                 point_step=32, row_step=64, data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=False)


def _can(ns: int, cid: int, data: bytes, error: bool = False):
    return t.new(t.CAN_FRAME, header=t.header(ns, "can0"), id=cid, is_extended=cid > 0x7FF, is_error=error,
                 dlc=len(data), data=np.frombuffer(data.ljust(8, b"\0"), np.uint8))


TEAM_MAP = """
[topics."/gps/fix"]
sensor = "gnss1"
pos_std_m = [1.0, 2.0, 3.0]
[topics."/ouster/points"]
sensor = "lidar"
rpy_deg = [0.0, 0.0, 180.0]
[topics."/can0/rx"]
sensor = "can"
bus = "vehicle"
[topics."/vel"]
sensor = "correvit"
rpy_deg = [0.0, 0.0, 90.0]
[mounting.lidar]
cad_xyz = [-0.5, 0.0, 0.2]
cad_rpy_deg = [0.0, 0.0, 0.0]
"""


def test_a_teams_bag_converts_value_by_value(tmp_path, capsys):
    t0 = 1_780_000_000 * 10**9  # Unix ns, as ROS stamps
    twist = t.new(t.TWIST_STAMPED, header=t.header(t0 + 30, "vel"),
                  twist=t.new("geometry_msgs/msg/Twist", linear=t.new("geometry_msgs/msg/Vector3", x=2.0, y=0.5)))
    _write_bag(tmp_path / "bag", [
        ("/gps/fix", t.NAV_SAT_FIX, t0, _fix(t0, -1)),  # no fix yet: nothing
        ("/gps/fix", t.NAV_SAT_FIX, t0 + 10, _fix(t0 + 10, 0)),  # no covariance: the map's pos_std_m
        ("/ouster/points", t.POINT_CLOUD2, t0 + 20, _cloud(t0 + 20)),
        ("/can0/rx", t.CAN_FRAME, t0 + 25, _can(t0 + 25, 0x123, b"\x01\x02\x03")),
        ("/can0/rx", t.CAN_FRAME, t0 + 26, _can(t0 + 26, 0x1ABCDEF0, b"", error=True)),
        ("/vel", t.TWIST_STAMPED, t0 + 30, twist),
        ("/rosout", t.TWIST_STAMPED, t0 + 40, twist),
    ])
    out = tmp_path / "run.mcap"
    assert main(["import", "ros2", str(tmp_path / "bag"), "--map", str(_map(tmp_path, TEAM_MAP)), "-o", str(out)]) == 0
    io = capsys.readouterr()
    summary = json.loads(io.out.splitlines()[-1])
    assert summary["unmapped"] == ["/rosout"] and summary["empty"] == {"/gps/fix": 1, "/can0/rx": 1}
    assert "FSD_CONFIG_OVERRIDES=" in io.err and '"mounting.lidar.cad_xyz": [-0.5, 0.0, 0.2]' in io.err
    recs = list(read_records(out))
    (ref,) = _msgs(recs, keys.ENU_REF)  # gnss1's first fix is the origin
    (fix,) = _msgs(recs, keys.GNSS_FIX)
    assert ref.header.stamp == fix.header.stamp == unix_to_gps_ns(t0 + 10)
    assert (ref.lat, fix.lat) == (math.radians(49.0), math.radians(49.0)) and fix.fix == GnssFixType.FIX_3D
    assert fix.pos_std.tolist() == [1.0, 2.0, 3.0] and np.abs(fix.enu).max() < 1e-9
    (cloud,) = _msgs(recs, keys.LIDAR_POINTS)
    assert cloud.header.frame == "lidar" and len(cloud.xyz) == 3  # the NaN return left out
    np.testing.assert_allclose(cloud.xyz, [[-1.0, -0.5, 0.1], [-3.0, 0.5, 0.2], [-4.0, -1.0, 0.3]], atol=1e-6)
    assert cloud.intensity.tolist() == [5, 7, 8] and cloud.time_offset_ns.tolist() == [0, 50_000, 75_000]
    (frame,) = _msgs(recs, keys.RAW_CAN)
    assert (frame.bus, frame.arbitration_id, frame.dlc, frame.data) == ("vehicle", 0x123, 3, b"\x01\x02\x03")
    assert frame.header.stamp == frame.rx_time_ns == unix_to_gps_ns(t0 + 25)
    (vel,) = _msgs(recs, keys.CORREVIT)
    assert (vel.vx, vel.vy) == pytest.approx((-0.5, 2.0)) and vel.speed == pytest.approx(math.hypot(2.0, 0.5))


@pytest.mark.parametrize(("text", "problem"), [
    ('[topics."/nope"]\nsensor = "imu"\n', "topic /nope is not in"),
    ('[topics."/vel"]\nsensor = "imu"\n', "topic /vel is geometry_msgs/msg/TwistStamped: sensor imu takes "
                                          "sensor_msgs/msg/Imu"),
    ('[topics."/vel"]\nsensor = "radar"\n', "topics./vel.sensor: 'radar' is no sensor"),
    ('[topics."/vel"]\nsensor = "correvit"\ncolour = 1\n', "topics./vel.colour: unknown key"),
    ('[topics."/fix"]\nsensor = "gnss1"\n', "topic /fix: none of its 1 messages converted: NavSatFix without a "
                                            "position covariance"),
    ('[topics."/vel"]\nsensor = "correvit"\n[mounting.lidar]\ncad_xyz = [1, 2]\n',
     "mounting.lidar.cad_xyz: expected 3 numbers"),
    ('topics = [', "not TOML"),
    ('time = "tai"\n[topics."/vel"]\nsensor = "correvit"\n', "time: expected unix or gps"),
])
def test_what_cannot_be_mapped_is_one_line(tmp_path, capsys, text, problem):
    twist = t.new(t.TWIST_STAMPED, header=t.header(5, "vel"))
    _write_bag(tmp_path / "bag", [("/vel", t.TWIST_STAMPED, 5, twist), ("/fix", t.NAV_SAT_FIX, 6, _fix(6, 0))])
    out = tmp_path / "run.mcap"
    assert main(["import", "ros2", str(tmp_path / "bag"), "--map", str(_map(tmp_path, text)), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert problem in err and err.startswith("fsd: ") and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_no_bag_is_one_line(tmp_path, capsys):
    m = _map(tmp_path, '[topics."/vel"]\nsensor = "correvit"\n')
    assert main(["import", "ros2", str(tmp_path / "missing"), "--map", str(m), "-o", str(tmp_path / "o.mcap")]) == 2
    assert "no such bag" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["import", "ros2", str(tmp_path / "empty"), "--map", str(m), "-o", str(tmp_path / "o.mcap")]) == 2
    assert "not a readable ROS 2 bag" in capsys.readouterr().err
