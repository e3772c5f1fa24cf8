"""The estimator service core over synthetic recordings of schema messages: flags, bad input, ordering."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from schemas import decode, encode, keys
from schemas.enums import StateFlags
from schemas.messages import VehicleState
from services.bench.estimator_drive import NS, T0_NS, DriveSpec, make_drive
from services.bench.estimator_records import GEOMETRY, settings_for, to_records
from services.common.record import Record
from services.estimator.core import STATE_KEY, EstimatorCore
from services.estimator.service import build, geometry_from_config, settings_from_config
from services.runtime import carconfig, harness
from services.runtime.carconfig import ConfigError

MS = 1_000_000


def run(records: list[Record], spec: DriveSpec, **kw: object) -> tuple[EstimatorCore, list[VehicleState]]:
    core = EstimatorCore(settings_for(spec, **kw), GEOMETRY)
    return core, [decode(r.key, r.payload) for r in harness.drive(core, records) if r.key == STATE_KEY]


def t_of(states: list[VehicleState]) -> np.ndarray:
    return (np.array([m.header.stamp for m in states]) - T0_NS) / NS


def pos_err(drive, states: list[VehicleState]) -> np.ndarray:
    return np.array([np.hypot(*(m.x[:2] - drive.truth_at(m.header.stamp)[:2])) for m in states])


def has(states: list[VehicleState], flag: StateFlags) -> np.ndarray:
    return np.array([bool(m.flags & flag) for m in states])


@pytest.fixture(scope="module")
def short():
    spec = DriveSpec(duration_s=8.0, t_circle_s=3.0, seed=7)
    drive = make_drive(spec)
    records = to_records(drive, truth=False, ins=False)
    core, states = run(records, spec)
    return spec, drive, records, core, states


def test_outputs_on_the_tick_grid(short) -> None:
    _, drive, _, _, states = short
    stamps = np.array([m.header.stamp for m in states])
    assert np.all(stamps % (5 * MS) == 0) and np.all(np.diff(stamps) == 5 * MS)
    assert len(states) == 1601  # 8 s at 200 Hz, both ends
    init = ~has(states, StateFlags.NOT_INITIALISED)
    assert not init[0] and init[1:].all()  # the first GNSS fix comes 2 ms after the first IMU sample
    ok = [m for m, i in zip(states, init, strict=True) if i]
    assert max(m.newest_age_ns for m in ok) <= 5 * MS and min(m.newest_age_ns for m in ok) >= 0
    assert pos_err(drive, ok[200:]).max() < 0.03
    assert all(m.flags == 0 for m in ok[10:])
    assert ok[100].accel[1] == pytest.approx(drive.truth_at(ok[100].header.stamp)[3] * 0.5, abs=0.3)  # v r


def test_harness_twice_byte_identical(short) -> None:
    spec, _, records, _, _ = short
    a = list(harness.drive(EstimatorCore(settings_for(spec), GEOMETRY), records))
    b = list(harness.drive(EstimatorCore(settings_for(spec), GEOMETRY), records))
    assert len(a) > 1000
    assert [(r.key, r.payload, r.stamp, r.log_time, r.seq) for r in a] == \
        [(r.key, r.payload, r.stamp, r.log_time, r.seq) for r in b]


def _shuffled(records: list[Record], seed: int) -> list[Record]:
    """Arrival (log_time) = stamp + uniform 0..50 ms, records in that order."""
    rng = np.random.default_rng(seed)
    arr = [dataclasses.replace(r, log_time=r.stamp + int(rng.uniform(0, 50 * MS))) for r in records]
    return sorted(arr, key=lambda r: r.log_time)


def test_shuffled_file_gives_the_same_states(short) -> None:
    spec, _, records, _, states = short
    _, again = run(_shuffled(records, 3), spec)
    assert len(again) == len(states)
    for a, b in zip(states, again, strict=True):
        assert a.header.stamp == b.header.stamp and a.flags == b.flags
        np.testing.assert_allclose(b.x, a.x, atol=1e-6, rtol=0)
        np.testing.assert_allclose(b.cov, a.cov, atol=1e-6, rtol=0)


def test_live_arrival_order_within_delay_gives_the_same_states(short) -> None:
    """Fed in arrival order (not sorted by stamp), with an output delay covering the 50 ms jitter."""
    spec, _, records, _, states = short
    core = EstimatorCore(settings_for(spec, output_delay_s=0.06), GEOMETRY)
    out = feed(core, _shuffled(records, 4))
    assert core.counts["late_applied"] == 0
    assert len(out) == len(states)
    for a, b in zip(states, out, strict=True):
        assert a.header.stamp == b.header.stamp and a.flags == b.flags
        np.testing.assert_allclose(b.x, a.x, atol=1e-6, rtol=0)


def test_late_message_applied_at_its_time(short) -> None:
    """Without an output delay, a GNSS fix 100 ms late still lands at its stamp (states after it change)."""
    spec, _, records, _, states = short
    i = next(k for k, r in enumerate(records) if r.key == keys.GNSS_FIX.key(antenna=1) and r.stamp > T0_NS + 4 * NS)
    late = records[i]
    moved = records[:i] + records[i + 1:]
    j = next(k for k, r in enumerate(moved) if r.stamp > late.stamp + 100 * MS)
    core = EstimatorCore(settings_for(spec), GEOMETRY)
    out = feed(core, [*moved[:j], late, *moved[j:]])
    assert core.counts["late_applied"] == 1 and len(out) == len(states)
    k = next(n for n, m in enumerate(states) if m.header.stamp > late.stamp + 120 * MS)
    np.testing.assert_allclose(out[k].x, states[k].x, atol=2e-3)
    np.testing.assert_allclose(out[-1].x, states[-1].x, atol=1e-6)  # converged back to the ordered run


def _msg_at(records: list[Record], key: str, after_s: float) -> Record:
    return next(r for r in records if r.key == key and r.stamp > T0_NS + after_s * NS)


def feed(core: EstimatorCore, records: list[Record]) -> list[VehicleState]:
    """Records in list order (arrival order), as the node shell would hand them over."""
    out: list[VehicleState] = []
    for r in records:
        if core.handler_for(r.key) is not None:
            out.extend(m for k, m in core.handle(r.key, decode(r.key, r.payload)) if k == STATE_KEY)
    out.extend(m for k, m in core.close() if k == STATE_KEY)
    return out


def _changed(rec: Record, stamp: int | None = None, **fields: object) -> Record:
    m = decode(rec.key, rec.payload)
    for k, v in fields.items():
        setattr(m, k, v)
    if stamp is not None:
        m.header.stamp = stamp
    return Record(rec.key, encode(m, rec.key), m.header.stamp, rec.log_time)


def test_bad_inputs_are_counted_and_harmless(short) -> None:
    spec, _, records, _, states = short
    g2 = _msg_at(records, keys.GNSS_FIX.key(antenna=2), 3.0)
    no_enu = _changed(g2, g2.stamp + 1, enu=np.array([math.nan, math.nan, math.nan]))  # the codec allows it
    head = _msg_at(records, keys.HEADING.key(), 4.0)
    future = _changed(head, head.stamp + 5 * NS)
    gnss = _msg_at(records, keys.GNSS_FIX.key(antenna=1), 4.0)
    arrival: list[Record] = []
    for r in records:
        arrival.append(r)
        if r is g2:
            arrival.append(no_enu)
        elif r is head:
            arrival.append(future)  # arrives now, stamped 5 s ahead
        elif r is gnss:
            arrival.append(gnss)  # the same sample twice
    core = EstimatorCore(settings_for(spec), GEOMETRY)
    imu = _msg_at(records, keys.IMU.key(), 4.0)
    nan = decode(imu.key, imu.payload)
    nan.header.stamp += 1
    nan.gyro = np.array([0.0, 0.0, math.nan])  # an in-process source, no codec in between
    out: list[VehicleState] = []
    for r in arrival:
        out.extend(m for k, m in core.handle(r.key, decode(r.key, r.payload)) if k == STATE_KEY)
        if r is imu:
            assert not core.handle(imu.key, nan)
    out.extend(m for k, m in core.close() if k == STATE_KEY)
    c = core.counts
    assert c["rejected.imu.nan"] == 1 and c["rejected.heading.future"] == 1 and c["rejected.gnss1.duplicate"] == 1
    assert c["rejected.gnss2.no_enu"] == 1
    assert c["rejected"] == 4
    assert len(out) == len(states)
    for a, b in zip(states, out, strict=True):
        np.testing.assert_array_equal(a.x, b.x)
        assert a.flags == b.flags


def test_too_late_is_rejected(short) -> None:
    spec, _, records, _, _ = short
    g = _msg_at(records, keys.GNSS_FIX.key(antenna=2), 4.0)
    core = EstimatorCore(settings_for(spec), GEOMETRY)
    for r in records:
        if core.handler_for(r.key) is not None:
            core.handle(r.key, decode(r.key, r.payload))
        if r.stamp > g.stamp + 600 * MS:
            break
    core.handle(g.key, decode(g.key, g.payload))
    assert core.counts["rejected.gnss2.late"] == 1


def test_dead_correvit_sets_timeout(short) -> None:
    spec, _, records, _, _ = short
    cut = T0_NS + 5 * NS
    kept = [r for r in records if not (r.key == keys.CORREVIT.key() and r.stamp >= cut)]
    _, states = run(kept, spec)
    t = t_of(states)
    flag = has(states, StateFlags.CORREVIT_TIMEOUT)
    last_cv = max(r.stamp for r in kept if r.key == keys.CORREVIT.key())
    late = (t * NS + T0_NS) > last_cv + 50 * MS
    assert flag[late].all() and not flag[(t > 0.5) & ~late].any()
    assert not has(states, StateFlags.IMU_TIMEOUT)[t > 0.5].any()


def test_gnss_outage_dead_reckoning() -> None:
    spec = DriveSpec(duration_s=18.0, gnss_outage_s=(5.0, 15.0), seed=2)
    drive = make_drive(spec)
    _, states = run(to_records(drive, truth=False, ins=False), spec)
    t = t_of(states)
    e = pos_err(drive, states)
    out = (t > 5.0) & (t < 15.0)
    assert 0.01 < e[out].max() < 1.5
    dr = has(states, StateFlags.DEAD_RECKONING)
    assert dr[(t > 5.6) & (t < 15.0)].all()  # last fix at 4.902 s, timeout 0.5 s
    assert not dr[(t > 0.5) & (t < 5.3)].any() and not dr[t > 15.2].any()
    assert has(states, StateFlags.GNSS1_TIMEOUT)[(t > 5.6) & (t < 15.0)].all()
    assert e[t > 16.0].max() < 0.1


def test_gnss_jumps_gated_and_flagged(short) -> None:
    spec0, _, _, _, _ = short
    jumps = ((3.0, 10.0, 0.0), (5.0, 0.0, -10.0), (6.5, 7.07, 7.07))
    spec = DriveSpec(duration_s=8.0, t_circle_s=3.0, seed=7, gnss_jumps=jumps)
    drive = make_drive(spec)
    core, states = run(to_records(drive, truth=False, ins=False), spec)
    _, ref = run(to_records(make_drive(spec0), truth=False, ins=False), spec0)
    moved = np.array([np.hypot(*(a.x[:2] - b.x[:2])) for a, b in zip(states, ref, strict=True)])
    assert moved.max() < 0.3
    t = t_of(states)
    flag = has(states, StateFlags.GNSS_OUTLIER)
    for tj, _, _ in jumps:
        epoch = round(tj * 10) / 10 + 0.002
        assert flag[(t >= epoch) & (t < epoch + 0.1)].all()
    assert flag.sum() == 3 * 20  # one epoch (100 ms, 20 ticks) each
    assert core.fusion.counters()["gnss"]["gated"] == 3


def test_slipping_wheels_not_trusted(short) -> None:
    spec, drive, records, _, _ = short
    bad = []
    for r in records:
        if r.key == keys.WHEELS.key() and T0_NS + 4 * NS <= r.stamp < T0_NS + 6 * NS:
            om = decode(r.key, r.payload).omega * np.array([1.0, 1.0, 1.4, 1.4])  # rear wheels spin up 40 %
            r = _changed(r, omega=om)
        bad.append(r)
    core, states = run(bad, spec)
    t = t_of(states)
    slip = has(states, StateFlags.WHEEL_SLIP)
    assert slip[(t > 4.01) & (t < 6.0)].all() and not slip[(t > 0.5) & (t < 4.0)].any()
    assert not slip[t > 6.01].any()
    assert core.counts["wheel_slip.wheel_rl"] == 200 and core.counts["wheel_slip.wheel_fl"] == 0
    vx_err = [abs(m.x[3] - drive.truth_at(m.header.stamp)[3]) for m in states[200:]]
    assert max(vx_err) < 0.02


def test_service_builds_from_car_config() -> None:
    conf = carconfig.load()
    core, sources = build(conf)
    assert isinstance(core, EstimatorCore) and sources == ()
    g = geometry_from_config(conf)
    assert g.heading_angle == pytest.approx(0.0)  # antenna B ahead of A
    assert g.gnss[0] == pytest.approx((-0.6, 0.0)) and g.gnss[1] == pytest.approx((0.4, 0.0))
    assert g.wheels[0] == pytest.approx((1.0, 0.6)) and g.wheels[3] == pytest.approx((-0.53, -0.59))
    s = settings_from_config(conf)
    assert s.output_rate_hz == 200.0 and s.history_s == 0.5
    assert s.gyro_sigma == pytest.approx(math.radians(0.0035) * math.sqrt(800))
    with pytest.raises(ConfigError, match=r"services\.estimator\.bogus"):
        settings_from_config(carconfig.load(overrides={"services.estimator.bogus": 1.0}))
    with pytest.raises(ConfigError, match="output_rate_hz"):
        settings_from_config(carconfig.load(overrides={"services.estimator.output_rate_hz": "fast"}))
    over = settings_from_config(carconfig.load(overrides={"services.estimator.timeouts_s": {"imu": 0.1}}))
    assert over.timeouts_s["imu"] == 0.1 and over.timeouts_s["gnss1"] == 0.5


def test_gnss_bias_settings_from_the_estimators_noise_gnss() -> None:
    """The bias state's sigma and tau follow [services.estimator.noise.gnss] (the profile the car's receiver
    runs), overridable per service."""
    conf = carconfig.load()
    g = conf.data["services"]["estimator"]["noise"]["gnss"]
    sigma, tau = g[f"{g['profile']}_correlated_std_m"], g["correlated_tau_s"]  # as deploy/car.toml has them
    s = settings_from_config(conf)
    assert s.gnss_bias and s.gnss_bias_std_m == sigma and s.gnss_bias_tau_s == tau
    cfg = s.fusion_config()
    assert cfg.gnss_bias and cfg.noise.gnss_bias_sigma == sigma and cfg.noise.gnss_bias_tau_s == tau
    sbas = settings_from_config(carconfig.load(overrides={"services.estimator.noise.gnss.profile": "sbas",
                                                          "services.estimator.noise.gnss.correlated_tau_s": 30.0}))
    assert sbas.gnss_bias_std_m == 0.8 and sbas.gnss_bias_tau_s == 30.0
    own = settings_from_config(carconfig.load(overrides={"services.estimator.gnss_bias_std_m": 0.05}))
    assert own.gnss_bias_std_m == 0.05
    with pytest.raises(ConfigError, match="gnss_bias"):
        settings_from_config(carconfig.load(overrides={"services.estimator.gnss_bias_tau_s": 0.0}))


# every figure of the simulator's truth, and of the estimator's assumption, that a reader could confuse
SIM_NOISE = {"sim.noise.imu.gyro_density_dps_rthz": 0.01, "sim.noise.imu.gyro_bias_dph": 50.0,
             "sim.noise.imu.gyro_bias_walk_dps_rthz": 0.005, "sim.noise.imu.accel_density_mg_rthz": 1.0,
             "sim.noise.gnss.profile": "standalone", "sim.noise.gnss.rtk_correlated_std_m": 0.5,
             "sim.noise.gnss.correlated_tau_s": 2.0, "sim.noise.gnss.heading_std_deg": 3.0,
             "sim.noise.correvit.speed_rel": 0.02, "sim.noise.correvit.angle_std_deg": 2.0,
             "sim.noise.wheels.omega_std_radps": 0.5, "sim.noise.lidar.range_std_m": 0.2,
             "sim.clocks.ouster_offset_s": 1.0, "sim.clocks.ouster_drift_ppm": 5.0}
EST_NOISE = {"services.estimator.noise.imu.gyro_density_dps_rthz": 0.01,
             "services.estimator.noise.imu.gyro_bias_dph": 50.0,
             "services.estimator.noise.imu.gyro_bias_walk_dps_rthz": 0.005,
             "services.estimator.noise.imu.accel_density_mg_rthz": 1.0,
             "services.estimator.noise.gnss.profile": "sbas",
             "services.estimator.noise.imu.gyro_scale_std": 0.01,
             "services.estimator.noise.correvit.scale_std": 0.01,
             "services.estimator.noise.correvit.mount_std_deg": 1.0,
             "services.estimator.noise.gnss.correlated_tau_s": 2.0,
             "services.estimator.noise.gnss.heading_std_deg": 3.0,
             "services.estimator.noise.correvit.speed_rel": 0.02,
             "services.estimator.noise.correvit.angle_std_deg": 2.0,
             "services.estimator.noise.wheels.omega_std_radps": 0.5}


def test_estimator_settings_ignore_the_simulators_truth() -> None:
    """[sim.noise.*] / [sim.clocks] are the simulator's; the filter's figures come from its own section only."""
    base = settings_from_config(carconfig.load())
    assert settings_from_config(carconfig.load(overrides=SIM_NOISE)) == base
    own = settings_from_config(carconfig.load(overrides=EST_NOISE))
    assert own.gyro_sigma == pytest.approx(math.radians(0.01) * math.sqrt(800))
    assert own.initial.bg == pytest.approx(math.radians(50.0) / 3600)
    assert own.q_bg == pytest.approx(math.radians(0.005) ** 2)
    assert own.accel_density == pytest.approx(1e-3 * 9.80665)
    assert own.gnss_bias_std_m == 0.8 and own.gnss_bias_tau_s == 2.0  # sbas's share, as the car runs
    assert own.heading_std_floor_rad == pytest.approx(math.radians(1.5))
    assert own.correvit_speed_rel == 0.02 and own.correvit_angle_std_rad == pytest.approx(math.radians(2.0))
    assert own.wheel_std_radps == 0.5
    assert own.gyro_scale_std == 0.01 and own.correvit_scale_std == 0.01
    assert own.correvit_mount_std_rad == pytest.approx(math.radians(1.0))
    # every noise-derived field moved, nothing else did
    changed = {f.name for f in dataclasses.fields(base) if getattr(base, f.name) != getattr(own, f.name)}
    assert changed == {"gyro_sigma", "initial", "q_bg", "accel_density", "gnss_bias_std_m", "gnss_bias_tau_s",
                       "heading_std_floor_rad", "correvit_speed_rel", "correvit_angle_std_rad", "wheel_std_radps",
                       "gyro_scale_std", "correvit_scale_std", "correvit_mount_std_rad"}
    with pytest.raises(ConfigError, match=r"services\.estimator\.noise\.imu\.accel_bias_mg: unknown key"):
        settings_from_config(carconfig.load(overrides={"services.estimator.noise.imu.accel_bias_mg": 0.04}))
    with pytest.raises(ConfigError, match=r"services\.estimator\.noise\.gnss\.profile: expected rtk"):
        carconfig.load(overrides={"services.estimator.noise.gnss.profile": "ppp"})


def test_simulator_noise_ignores_the_estimators_assumption() -> None:
    """The simulated sensors (and the simulated OS1's range noise and clock) follow [sim.noise.*] and
    [sim.clocks] only: the same bytes whatever the estimator's section says."""
    from services.sim.engine import SimEngine, to_records
    from services.sim.lidar_sim import LidarSimConfig
    from services.sim.sensors import SensorSuite
    from services.sim.track_builtin import builtin_track

    def suite_figures(conf) -> dict:
        s = SensorSuite(conf, seed=3)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in vars(s).items()
                if isinstance(v, float | int | str | np.ndarray) and k not in ("cfg",)}

    base, est = carconfig.load(), carconfig.load(overrides={**EST_NOISE, "services.lidar.noise.range_std_m": 0.2,
                                                          "services.lidar.clock.offset_s": 1.0})
    assert suite_figures(est) == suite_figures(base)
    lb, le = LidarSimConfig.from_car_config(base), LidarSimConfig.from_car_config(est)
    assert le.detection == lb.detection and le.clock == lb.clock

    def first_records(conf) -> list[bytes]:
        tr = builtin_track("acceleration")
        engine = SimEngine(conf, tr, seed=3, lidar=False, t_max_s=1.0)
        return [r.payload for r in to_records(engine)]

    assert first_records(est) == first_records(base)
    sim = suite_figures(carconfig.load(overrides=SIM_NOISE))
    assert sim["gyro_sigma"] == pytest.approx(math.radians(0.01) * math.sqrt(800))
    assert sim["gnss_std"] == 2.5 and sim["heading_sigma"] == pytest.approx(math.radians(3.0))


def test_gnss_r_is_what_the_bias_leaves_of_the_reported_std(short) -> None:
    """pos_std 1.92 cm as the simulator reports it (1.2 cm white + 1.5 cm common) -> R of 1.2 cm per axis."""
    spec, _, records, _, _ = short
    events: list = []
    core = EstimatorCore(settings_for(spec, gnss_bias=True, gnss_bias_std_m=0.015), GEOMETRY, events)
    fix = next(r for r in records if r.key == keys.GNSS_FIX.key(antenna=1))
    m = decode(fix.key, fix.payload)
    m.pos_std = np.array([math.hypot(0.012, 0.015)] * 2 + [0.05])
    core.handle(fix.key, m)
    core.close()
    ((_, _, _, r, _),) = [e for e in events if e[0] == "gnss"]
    np.testing.assert_allclose(r, [0.012**2, 0.012**2], rtol=1e-9)


def test_invalid_gnss_std_is_rejected_before_the_filter(short) -> None:
    """A reported std whose square overflows gives an invalid R: rejected ("invalid"), counted, by the core
    (the filter never sees it); the rest is unchanged."""
    spec, _, records, _, states = short
    g1 = _msg_at(records, keys.GNSS_FIX.key(antenna=1), 4.0)
    bad = _changed(g1, g1.stamp + 1, pos_std=np.array([1e200, 0.02, 0.05]))
    arrival = [x for r in records for x in ((r, bad) if r is g1 else (r,))]
    core = EstimatorCore(settings_for(spec), GEOMETRY)
    out = [m for r in arrival for k, m in core.handle(r.key, decode(r.key, r.payload)) if k == STATE_KEY]
    out.extend(m for k, m in core.close() if k == STATE_KEY)
    assert core.counts["rejected.gnss1.invalid"] == 1 and core.counts["rejected"] == 1
    assert core.fusion.counters()["gnss"]["invalid"] == 0
    assert len(out) == len(states)
    for a, b in zip(states, out, strict=True):
        np.testing.assert_array_equal(a.x, b.x)


def test_mismatch_scales_the_simulator_from_the_filters_figures() -> None:
    """tests/estimator/mismatch.py: the simulator's IMU, GNSS and Correvit noise at k times the filter's, the
    receiver still reporting the filter's figure; the filter's own settings untouched."""
    from tests.estimator.mismatch import mismatch_overrides

    base = carconfig.load(overrides={"services.estimator.noise.imu.gyro_density_dps_rthz": 0.01})
    over = mismatch_overrides(base, 2.0)
    assert over["sim.noise.imu.gyro_density_dps_rthz"] == 0.02  # from the filter's figure, not the simulator's
    assert over["sim.noise.imu.accel_bias_mg"] == 2 * base.get("sim.noise.imu.accel_bias_mg")  # the filter has none
    assert over["sim.noise.gnss.standalone_correlated_std_m"] == 4.0 and over["sim.noise.gnss.heading_std_deg"] == 0.6
    # the filter's gyro-bias prior covers the simulator's in-run bias and its per-run turn-on bias together
    assert over["sim.noise.imu.gyro_bias_dph"] == 2 * base.get("sim.noise.imu.gyro_bias_dph")
    assert over["sim.noise.correvit.speed_rel"] == 0.004 and over["sim.noise.gnss.reported_std_scale"] == 0.5
    assert mismatch_overrides(base, 2.0, honest_receiver=True)["sim.noise.gnss.reported_std_scale"] == 1.0
    assert all(k.startswith("sim.noise.") for k in over)
    mixed = carconfig.load(overrides={"services.estimator.noise.imu.gyro_density_dps_rthz": 0.01, **over})
    assert settings_from_config(mixed) == settings_from_config(base)
