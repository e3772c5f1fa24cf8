"""The live viewer as its own process: a router, a publisher of states and truth, `view --save --count`."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import numpy as np

from schemas import Header, encode, keys
from schemas import messages as m
from services.common.timebase import gps_to_unix_ns
from services.runtime import zsession
from tests.conftest import PY, spawn, stop
from tests.viewer.conftest import (
    MS,
    T0,
    TRUTH_LLA,
    enu_ref_frame,
    enu_reference,
    estimate_at,
    read_rrd,
    to_estimator,
    truth_pose,
)

COUNT = 300


def _publish(ep: str, done: threading.Event, published: dict[int, np.ndarray]) -> None:
    session = zsession.open_client(ep)
    ref = enu_ref_frame()
    try:
        i = 0
        while not done.is_set() and i < 20_000:
            t = T0 + i * 10 * MS
            if i % 20 == 0:
                session.put(keys.ENU_REF.key(), encode(enu_reference(ref.lat0, ref.lon0, ref.alt0, t)))
                session.put(keys.TRUTH_ORIGIN.key(), encode(enu_reference(*TRUTH_LLA, t)))
            p = truth_pose(t)
            session.put(keys.TRUTH_STATE.key(), encode(m.TruthState(
                header=Header(t, i), pose=p, vel=np.array([10.0, 0.0]), yaw_rate=0.5, accel=np.zeros(2),
                wheel_omega=np.zeros(4), steering=0.0, brakes=np.zeros(2), slip_angle=0.0, lap=0)))
            est = estimate_at(t)
            published[t] = est
            session.put(keys.STATE.key(), encode(m.VehicleState(
                header=Header(t, i), x=np.r_[est, 10.0, 0.0, 0.5], cov=np.eye(6) * 0.01, flags=0, newest_age_ns=0,
                accel=np.zeros(2))))
            i += 1
            time.sleep(0.003)
    finally:
        session.close()


def test_live_view_saves_what_it_received(router, tmp_path):
    out = tmp_path / "live.rrd"
    viewer = spawn([PY, "-m", "services.viewer.cli", "view", "--connect", router, "--save", str(out),
                    "--count", str(COUNT), "--duration", "40"], stdout=subprocess.PIPE, text=True)
    done = threading.Event()
    published: dict[int, np.ndarray] = {}
    pub = threading.Thread(target=_publish, args=(router, done, published), daemon=True)
    pub.start()
    try:
        stdout, _ = viewer.communicate(timeout=60)
    finally:
        done.set()
        pub.join(10)
        stop(viewer)
    assert viewer.returncode == 0
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["shown"] == COUNT and summary["rejected"] == 0

    ents = read_rrd(out)
    car = ents["/world/car"]
    by_unix = {gps_to_unix_ns(t): v for t, v in published.items()}
    assert car.stamps == sorted(set(car.stamps)) and set(car.stamps) <= set(by_unix)
    assert len(car.stamps) >= COUNT // 2 // 2 - 20  # about half the samples are states, logged at <= 50 Hz
    trans = np.array(ents["/world/car"].columns["Transform3D:translation"])[:, 0, :2]
    np.testing.assert_allclose(trans, [by_unix[s][:2] for s in car.stamps], atol=1e-3)
    truth = ents["/world/truth/car"]  # the origins arrive every 20th cycle: truth is aligned and shown
    first = truth.stamps[0] - gps_to_unix_ns(0)
    want = to_estimator(truth_pose(first)[:2][None])[0]
    np.testing.assert_allclose(np.array(truth.columns["Transform3D:translation"][0][0])[:2], want, atol=1e-3)
