"""Delayed, out-of-order readings: states inserted by splitting the process
model's factor (paper III-C, Fig. 1)."""

import gtsam
import numpy as np
import pytest

from allsource.estimator import Estimator
from allsource.measurement import Measurement, sort_by_arrival
from allsource.runner import run
from allsource.sim.delivery import with_latency
from allsource.sim.scenario import load_scenario, simulate


def _short(seconds):
    sc = load_scenario("demo")
    return sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": seconds})})


def _full(rig_ms):
    """The full-history smoother: these tests check the whole graph's structure."""
    rig, ms = rig_ms
    return rig.model_copy(update={"estimator": rig.estimator.model_copy(update={"smoother": "full"})}), ms


def _batch_positions(res):
    return {round(t, 6): pose.translation() for t, pose, _ in res.estimator.trajectory(batch=True)}


def _live_factors(est):
    g = est.backend.factors()
    return [g.at(i) for i in range(g.size()) if g.exists(i)]


def _check_motion_chain(est):
    """Exactly one IMU factor between each pair of consecutive states, none stale."""
    states = sorted(est.timeline, key=lambda s: s.t)
    pose_to_t = {s.pose: s.t for s in states}
    imu = [f for f in _live_factors(est) if isinstance(f, gtsam.CombinedImuFactor)]
    spans = sorted((pose_to_t[f.keys()[0]], pose_to_t[f.keys()[2]]) for f in imu)
    expected = [(a.t, b.t) for a, b in zip(states[:-1], states[1:])]
    assert spans == expected
    assert est.factor_count("motion") == len(imu) == len(states) - 1


def _factor_signature(est, values_by_time, baro_by_time):
    """Every live factor as (state times it touches, type, error at a common point)."""
    pose_t = {s.pose: s.t for s in est.timeline}
    vel_t = {s.vel: s.t for s in est.timeline}
    v = gtsam.Values()
    for s in est.timeline:
        pose, vel = values_by_time[round(s.t, 6)]
        v.insert(s.pose, pose)
        v.insert(s.vel, vel)
    for t, k in est.bias_keys("baro").items():
        v.insert(k, baro_by_time[round(t, 6)])
        pose_t[k] = t
    out = []
    for f in _live_factors(est):
        times = tuple(sorted(round(pose_t.get(k, vel_t.get(k, -1.0)), 6) for k in f.keys()))
        out.append((times, type(f).__name__, round(f.error(v), 9)))
    return sorted(out)


@pytest.mark.parametrize("sensors, order", [(["imu", "gps"], "smoother"), (["imu", "gps"], "states_last"),
                                            pytest.param(["imu", "gps", "baro", "compass", "odom"], "smoother",
                                                         marks=pytest.mark.slow)])
def test_fixed_lag_in_order_and_delayed_agree(sensors, order):
    """The fixed-lag smoother commits nothing past the data horizon and finishes with the
    updates the latency allows, so each state leaves the window with the same data
    whatever the arrival order. What is left is iSAM2 taking another path to it: each
    state must leave at a converged linearization point, which the fixed lag's default
    relinearization threshold of 1 cm gives (measured 0.0 m for IMU + GPS, 3.1e-11 m with
    five sensors over 60 s, the barometer on the grid; with a state per barometer reading
    2.6e-9 m, and with 5 cm 6.0e-5 m)."""
    margin = 1e-6
    sim = simulate(_short(60), sensors)
    rig = sim.rig.model_copy(update={"estimator": sim.rig.estimator.model_copy(update={"fixed_lag_order": order})})
    r_in = run(*with_latency(rig, sim.measurements, 2.0, seed=4, delayed=False))
    r_d = run(*with_latency(rig, sim.measurements, 2.0, seed=4, delayed=True))
    assert r_in.estimator.cfg.fixed_lag_order == order
    assert r_in.estimator.smoother == "fixed_lag" and len(r_in.estimator.archive) > 40
    assert not r_in.rejections and not r_d.rejections
    a, b = _batch_positions(r_in), _batch_positions(r_d)
    assert a.keys() == b.keys()
    assert max(np.linalg.norm(a[t] - b[t]) for t in a) < margin


@pytest.mark.slow
def test_in_order_and_delayed_agree_with_imu():
    sim = simulate(_short(60), ["imu", "gps", "baro", "compass", "odom"])
    r_in = run(*_full(with_latency(sim.rig, sim.measurements, 2.0, seed=4, delayed=False)))
    r_d = run(*_full(with_latency(sim.rig, sim.measurements, 2.0, seed=4, delayed=True)))
    assert not r_in.rejections and not r_d.rejections
    a, b = _batch_positions(r_in), _batch_positions(r_d)
    assert a.keys() == b.keys() and len(a) > 300
    diff = max(np.linalg.norm(a[t] - b[t]) for t in a)
    assert diff < 1e-6  # measured 4.9e-9 m
    _check_motion_chain(r_d.estimator)
    # the delayed run really was out of order: many states were inserted
    tl = list(r_d.estimator.timeline)
    assert sum(1 for s, nxt in zip(tl, tl[1:]) if s.index > nxt.index) > 50


def test_constant_velocity_factors_split_the_same_way():
    """Without an IMU the constant-velocity factor is split like the IMU's: the
    delayed run ends with the very same graph (same factors on the same state
    times, same error at a common point)."""
    sim = simulate(_short(30), ["gps", "odom", "compass", "baro"])
    r_in = run(*_full(with_latency(sim.rig, sim.measurements, 2.0, seed=4, delayed=False)))
    r_d = run(*_full(with_latency(sim.rig, sim.measurements, 2.0, seed=4, delayed=True)))
    point = {round(t, 6): (p, v) for t, p, v in r_in.trajectory}
    est = r_in.estimator.estimate_values()
    baro = {round(t, 6): est.atDouble(k) for t, k in r_in.estimator.bias_keys("baro").items()}
    sig_in = _factor_signature(r_in.estimator, point, baro)
    sig_d = _factor_signature(r_d.estimator, point, baro)
    assert len(sig_in) > 100 and sig_in == sig_d
    tl = list(r_d.estimator.timeline)
    assert sum(1 for s, nxt in zip(tl, tl[1:]) if s.index > nxt.index) > 5


def test_fig1_late_barometer_gets_its_own_state():
    """IMU + GPS at 1 Hz; a barometer reading valid at 2.4 s arrives at 3.7 s,
    after the update at 3 s committed the IMU factor x(2 s) -> x(3 s)."""
    sim = simulate(_short(10), ["imu", "gps", "baro"])
    rig = sim.rig.model_copy(update={"sensors": [
        s.model_copy(update={"latency_s": 1.5}) if s.id == "baro" else s for s in sim.rig.sensors]})
    baro = [m for m in sim.measurements if m.sensor_id == "baro" and abs(m.t_valid - 2.4) < 1e-9][0]
    stream = [m for m in sim.measurements if m.sensor_id in ("imu", "gps")]
    est = Estimator(rig, smoother="full")
    for m in [m for m in stream if m.t_arrival <= 3.7]:
        est.process(m)
    x2, x3 = est.timeline.find(2.0), est.timeline.find(3.0)
    imu = {(f.keys()[0], f.keys()[2]) for f in _live_factors(est) if isinstance(f, gtsam.CombinedImuFactor)}
    assert (x2.pose, x3.pose) in imu  # committed by the update at 3 s
    n_before = len(_live_factors(est))
    est.process(Measurement(baro.sensor_id, 2.4, 3.7, baro.value))
    for m in [m for m in stream if 3.7 < m.t_arrival <= 4.2]:
        est.process(m)
    # the 4 s update has run: x(2.4) exists between x(2) and x(3), the old factor is gone
    x25 = est.timeline.find(2.4)
    assert x25 is not None and x25.index > x3.index  # created after x(3): inserted
    imu = {(f.keys()[0], f.keys()[2]) for f in _live_factors(est) if isinstance(f, gtsam.CombinedImuFactor)}
    assert (x2.pose, x3.pose) not in imu
    assert (x2.pose, x25.pose) in imu and (x25.pose, x3.pose) in imu
    baro_f = [f for f in _live_factors(est) if isinstance(f, gtsam.BarometricFactor)]
    assert [f.keys()[0] for f in baro_f] == [x25.pose]
    # one factor out, two IMU + barometer + its bias prior in; plus the 4 s update's own
    assert len(_live_factors(est)) >= n_before - 1 + 4
    _check_motion_chain(est)


def test_too_old_and_before_start_are_rejected():
    sim = simulate(_short(30), ["imu", "gps"])
    rig = sim.rig.model_copy(update={"estimator": sim.rig.estimator.model_copy(update={"max_delay_s": 5.0})})
    extra = [Measurement.make("gps", 12.0, [0, 0, 0], t_arrival=20.0),   # 8 s late > 5 s
             Measurement.make("gps", -3.0, [0, 0, 0], t_arrival=0.5)]   # before the first state
    res = run(*_full((rig, sort_by_arrival(list(sim.measurements) + extra))))
    assert res.rejections == {"gps: older than max_delay_s": 1, "gps: before the first state": 1}
    _check_motion_chain(res.estimator)
