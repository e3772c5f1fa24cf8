"""The round trip through a ROS 2 bag: `fsd export ros2` then `fsd import ros2` gives the estimator the same
inputs, lossless, so the same output to 1e-9 (issue #17's check), in both storages."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from schemas import decode, keys
from services import registry
from services.recorder.mcap_io import read_records
from services.ros2 import mapfile
from services.ros2.bag_export import export_file
from services.ros2.bag_import import import_bag
from services.runtime.harness import drive as drive_core
from tests.ros2.test_import import ROUND_TRIP_MAP

FULL_MAP = ROUND_TRIP_MAP.replace('[topics."/fsd/truth/state"]\nsensor = "truth"\n', "") + """
[topics."/fsd/sensor/heading"]
sensor = "heading"
[topics."/fsd/sensor/wheels"]
sensor = "wheels"
[topics."/fsd/sensor/steering"]
sensor = "steering"
[topics."/fsd/sensor/brakes"]
sensor = "brakes"
"""
# what the estimator reads of a recording (not its own latched state and snapshot: a fresh run)
INPUTS = (keys.IMU, keys.GNSS_FIX, keys.HEADING, keys.CORREVIT, keys.WHEELS, keys.STEERING, keys.ENU_REF)


def _msgs(records, stream):
    return [decode(r.key, r.payload) for r in records if stream.matches(r.key)]


def _states(records, config) -> list:
    core, _ = registry.build("estimator", config)
    inputs = [r for r in records if any(s.matches(r.key) for s in INPUTS)]
    return [decode(r.key, r.payload) for r in drive_core(core, inputs) if r.key == keys.STATE.key()]


@pytest.fixture(scope="module", params=["mcap", "sqlite3"])
def back(request, drive_file, config, tmp_path_factory) -> list:
    d: Path = tmp_path_factory.mktemp(f"full_{request.param}")
    export_file(drive_file, d / "bag", config, storage=request.param)
    (d / "map.toml").write_text(FULL_MAP)
    res = import_bag(d / "bag", mapfile.load(d / "map.toml"), d / "run.mcap")
    assert not res.rejected and not res.empty
    return list(read_records(d / "run.mcap"))


def test_heading_wheels_steering_brakes_come_back_exactly(back, drive):
    for stream, fields in ((keys.HEADING, ("heading", "std")), (keys.WHEELS, ("omega",)),
                           (keys.STEERING, ("angle",)), (keys.BRAKES, ("front", "rear"))):
        a, b = _msgs(drive, stream), _msgs(back, stream)
        assert len(a) == len(b) > 10, stream.template
        for x, y in zip(a, b, strict=True):
            assert x.header.stamp == y.header.stamp
            for f in fields:
                if f == "heading":  # through a quaternion and back: to the last bits
                    assert math.isclose(y.heading, x.heading, rel_tol=0, abs_tol=1e-15)
                else:
                    assert np.array_equal(np.asarray(getattr(x, f)), np.asarray(getattr(y, f))), (stream.template, f)


def test_the_estimator_gives_the_same_output(back, drive, config):
    a, b = _states(drive, config), _states(back, config)
    assert len(a) == len(b) > 100
    worst_x = worst_p = 0.0
    for sa, sb in zip(a, b, strict=True):
        assert (sa.header.stamp, sa.flags) == (sb.header.stamp, sb.flags)
        worst_x = max(worst_x, float(np.max(np.abs(sb.x - sa.x))))
        worst_p = max(worst_p, float(np.max(np.abs(sb.cov - sa.cov))))
    print(f"round trip: {len(a)} states, max |dx| {worst_x:.3g}, max |dP| {worst_p:.3g}")
    assert worst_x <= 1e-9 and worst_p <= 1e-9, (worst_x, worst_p)
    # and the estimate is a real one: the car moved on the acceleration straight
    assert math.hypot(*(a[-1].x[:2] - a[0].x[:2])) > 5.0


HAND_MAP = """
time = "gps"
[origin]
lla_deg = [49.0, 8.0, 110.0]
[topics."/vectornav/heading"]
sensor = "heading"
std_deg = 0.5
[topics."/wheel_speeds"]
sensor = "wheels"
joints = ["FL", "FR", "RL", "RR"]
[topics."/steering"]
sensor = "steering"
joints = ["steer"]
[topics."/brakes"]
sensor = "brakes"
"""


def test_a_hand_made_bag_of_joint_states_and_a_heading_imports_value_by_value(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from services.foxglove.geometry import yaw_quaternion
    from services.ros2 import types as t

    def joints(ns, names, **values):
        return t.new(t.JOINT_STATE, header=t.header(ns, "base_link"), name=names,
                     **{k: np.asarray(v, float) for k, v in values.items()})

    q = yaw_quaternion(2.5)
    heading = t.new(t.IMU, header=t.header(1_000, "gps"),
                    orientation=t.new("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]))
    msgs = [  # a team's order of the wheels, extra joints, a message without the steering joint
        ("/vectornav/heading", t.IMU, 1_000, heading),
        ("/wheel_speeds", t.JOINT_STATE, 2_000, joints(2_000, ["RR", "RL", "FR", "FL", "motor"],
                                                       velocity=[4.0, 3.0, 2.0, 1.0, 99.0])),
        ("/steering", t.JOINT_STATE, 3_000, joints(3_000, ["steer"], position=[-0.25])),
        ("/steering", t.JOINT_STATE, 3_500, joints(3_500, ["other"], position=[0.1])),
        ("/brakes", t.JOINT_STATE, 4_000, joints(4_000, ["brake_front", "brake_rear"], effort=[2.0e6, 1.5e6])),
    ]
    store = t.store()
    with Writer(tmp_path / "bag", version=8, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for topic, msgtype, stamp, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=store)
            w.write(conns[topic], stamp, store.serialize_cdr(msg, msgtype))
    (tmp_path / "map.toml").write_text(HAND_MAP)
    res = import_bag(tmp_path / "bag", mapfile.load(tmp_path / "map.toml"), tmp_path / "run.mcap")
    back = list(read_records(tmp_path / "run.mcap"))
    [h] = _msgs(back, keys.HEADING)
    assert h.header.stamp == 1_000 and math.isclose(h.heading, 2.5, abs_tol=1e-15)
    assert h.std == math.radians(0.5)  # no variance in the message: the map's
    [wh] = _msgs(back, keys.WHEELS)
    assert wh.omega.tolist() == [1.0, 2.0, 3.0, 4.0]  # by name, in fl, fr, rl, rr order
    [st] = _msgs(back, keys.STEERING)
    assert (st.header.stamp, st.angle) == (3_000, -0.25)
    [br] = _msgs(back, keys.BRAKES)
    assert (br.front, br.rear) == (2.0e6, 1.5e6)
    assert res.rejected == {"/steering": 1} and "'steer'" in res.reasons["/steering"]


@pytest.mark.parametrize("entry, problem", [
    ('sensor = "wheels"\njoints = ["a", "b"]', "joints: expected 4 joint names"),
    ('sensor = "imu"\njoints = ["a"]', "joints: only for"),
    ('sensor = "heading"\nstd_deg = -1.0', "std_deg: must be positive"),
    ('sensor = "gnss1"\nstd_deg = 1.0', "std_deg: only for heading"),
])
def test_bad_joint_and_heading_entries_are_one_line(tmp_path, entry, problem):
    (tmp_path / "map.toml").write_text(f'[topics."/x"]\n{entry}\n')
    with pytest.raises(mapfile.MapError, match=problem):
        mapfile.load(tmp_path / "map.toml")
