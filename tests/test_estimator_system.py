"""System tests on the simulated demo city drive (seed 1, 400 s, ~3.0 km)."""

import numpy as np
import pytest

from allsource.evaluation.metrics import Reference, error_stats, position_errors
from allsource.measurement import Measurement, sort_by_arrival
from allsource.runner import run
from allsource.sim.scenario import load_scenario, simulate


@pytest.fixture(scope="module")
def demo():
    return load_scenario("demo")


@pytest.fixture(scope="module")
def imu_gps(demo):
    sim = simulate(demo, ["imu", "gps"])
    return sim, run(sim.rig, sim.measurements)


@pytest.mark.slow
def test_imu_gps_accuracy_and_consistency(imu_gps):
    sim, res = imu_gps
    t, p, R, C = res.online()
    st = error_stats(t, p, Reference.from_truth(sim.truth), R, C)
    # measured: RMS 1.29 m, coverage 100/100/100 %, mean NEES 2.71
    assert st.n >= 395
    assert st.rms_m < 3.0
    assert min(st.coverage_3sigma) >= 0.95
    # 3-dof NEES averages 3 when consistent; successive updates are correlated, so the
    # chi-square interval of independent samples is too tight: accept a factor-2 band
    assert 1.5 < st.nees_mean < 6.0
    assert not res.rejections


@pytest.mark.slow
def test_imu_alone_drifts_inside_its_bound(demo):
    sim = simulate(demo, ["imu"])
    res = run(sim.rig, sim.measurements)
    t, p, R, C = res.online()
    ref = Reference.from_truth(sim.truth)
    err = np.linalg.norm(position_errors(t, p, ref), axis=1)
    st = error_stats(t, p, ref, R, C)
    # measured: at most 7.7 m in the first 20 s, 4.4 km at the end; coverage 100 % on each axis
    assert err[-1] > 100 * max(err[:20].max(), 0.1)
    assert np.all(np.diff(np.sqrt(np.einsum("nii->n", C))) > -1e-6)  # the bound only grows
    assert min(st.coverage_3sigma) >= 0.95


@pytest.mark.slow
def test_gps_unplugged_for_60s_then_back(demo):
    sim = simulate(demo, ["imu", "gps"])
    gps_cfg = sim.rig.sensor("gps")
    events = [(150.0, lambda e: e.remove_sensor("gps")), (210.0, lambda e: e.add_sensor(gps_cfg))]
    res = run(sim.rig, sim.measurements, schedule=events)
    t, p, R, C = res.online()
    err = np.linalg.norm(position_errors(t, p, Reference.from_truth(sim.truth)), axis=1)
    # 60 fixes dropped while it was out, each counted
    assert res.rejections == {"gps: sensor not active": 60}
    gap = (t > 152) & (t < 210)
    back = t >= 220  # within 10 s of its return
    # measured: max 12.0 m during the outage, 3.2 m at the first update after the return, max 2.4 m from 220 s on
    assert err[gap].max() > err[back].max()
    assert err[back].max() < 3.0


@pytest.mark.slow
def test_bad_input_is_counted_and_the_run_goes_on(demo):
    sim = simulate(demo.model_copy(update={"route": demo.route.model_copy(update={"duration_s": 60})}),
                   ["imu", "gps", "baro"])
    bad = [Measurement.make("gps", 10.5, [np.nan, 0, 0]),
           Measurement.make("gps", 11.5, [1.0, 2.0]),
           Measurement.make("lidar_9", 12.5, [1.0]),
           Measurement.make("imu", 13.005, [0, 0, 9.8, 0, 0, 0], t_arrival=13.0151),
           Measurement.make("baro", 14.5, [5.0]),
           Measurement.make("gps", 15.5, [0, 0, 0], covariance=-np.eye(3))]
    stream = sort_by_arrival(list(sim.measurements) + bad)
    # a reading whose arrival time goes backwards
    stream.insert(len(stream) // 2, Measurement.make("gps", 1.0, [0, 0, 0]))
    res = run(sim.rig, stream)
    assert res.rejections == {
        "gps: non-finite value": 1,
        "gps: wrong value size": 1,
        "lidar_9: unknown sensor": 1,
        "imu: IMU sample not after the previous one": 1,
        "baro: pressure # Pa out of range": 1,   # reasons are categories: the values are examples
        "gps: covariance not symmetric positive definite": 1,
        "gps: arrival time going backwards": 1,
    }
    t, p, R, C = res.online()
    st = error_stats(t, p, Reference.from_truth(sim.truth))
    assert st.n >= 58 and st.rms_m < 3.0  # measured 1.34 m, as without the bad readings


@pytest.mark.slow
def test_sensor_plugged_in_while_running(demo):
    sc = demo.model_copy(update={"route": demo.route.model_copy(update={"duration_s": 80})})
    sim = simulate(sc, ["imu", "gps", "baro"])
    rig = sim.rig.with_sensors(["imu", "gps"])
    baro = sim.rig.sensor("baro")
    res = run(rig, sim.measurements, schedule=[(40.0, lambda e: e.add_sensor(baro))])
    est = res.estimator
    n_baro = est.factor_count("barometer")
    # readings before 40 s are rejected as unknown, after it each makes a factor
    assert res.rejections == {"baro: unknown sensor": 200}
    assert 195 <= n_baro <= 201


def test_advance_runs_updates_when_sensors_fall_silent(demo):
    from allsource.estimator import Estimator
    sc = demo.model_copy(update={"route": demo.route.model_copy(update={"duration_s": 20})})
    sim = simulate(sc, ["imu", "gps"])
    est = Estimator(sim.rig)
    for m in sim.measurements:
        if m.t_arrival <= 10.0:
            est.process(m)
    n = len(est.solutions)
    sols = est.advance(15.0)  # nothing arrives from 10 s to 15 s: updates at 10, 11, ..., 15 s
    assert len(sols) == 6 and len(est.solutions) == n + 6
    # with no IMU data the filler states are bridged by constant velocity, each
    # once the IMU sample that could have covered it is overdue (one update
    # later): the solution keeps coming, its uncertainty growing
    assert [round(s.t, 6) for s in sols] == [10.0, 10.0, 11.0, 12.0, 13.0, 14.0]
    var = [np.trace(s.position_cov) for s in sols[1:]]
    assert all(b > a for a, b in zip(var, var[1:]))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_covariance_covers_a_120s_aiding_loss(demo, seed):
    """IMU + GPS, the GPS out from 150 to 270 s: over the outage and the first
    fixes after it the 3-sigma bound covers the error on each axis and the NEES
    stays near its 3 (measured: seeds 1-3 NEES 0.96 / 0.62 / 3.32, cover 100 %;
    over seeds 1-10 in docs/benchmarks.md). The simulator draws the IMU exactly
    as the estimator models it (white noise, bias random walk, initial bias
    from the prior), so the bound is the model's own."""
    sim = simulate(demo.model_copy(update={"seed": seed}), ["imu", "gps"])
    gps = sim.rig.sensor("gps")
    ev = [(150.0, lambda e: e.remove_sensor("gps")), (270.0, lambda e: e.add_sensor(gps))]
    res = run(sim.rig, sim.measurements, schedule=ev)
    t, p, R, C = res.online()
    w = (t > 150) & (t < 275)
    st = error_stats(t[w], p[w], Reference.from_truth(sim.truth), R[w], C[w])
    assert st.nees_mean < 4.0, st
    assert min(st.coverage_3sigma) >= 0.95, st
