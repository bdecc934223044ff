"""The fixed-lag backend: bounded state, the whole trajectory kept, readings older
than the window rejected with their own reason, prediction between updates."""

import logging

import numpy as np
import pytest

from allsource.estimator import Estimator
from allsource.evaluation.metrics import Reference, error_stats
from allsource.measurement import Measurement
from allsource.runner import run
from allsource.sim.scenario import load_scenario, simulate


@pytest.fixture(scope="module")
def sim120():
    sc = load_scenario("demo")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 120})})
    return simulate(sc, ["imu", "gps", "baro", "compass", "odom"])


@pytest.mark.slow
def test_window_stays_bounded_and_the_trajectory_is_whole(sim120):
    res = run(sim120.rig, sim120.measurements)
    est = res.estimator
    assert est.smoother == "fixed_lag" and est.n_states > 100
    # 10 s lag at a state a second (the 5 Hz barometer attaches to the grid), plus the
    # horizon: 12 states measured
    assert len(est.timeline) < 20
    assert len(est.motion.samples) < 1500            # raw IMU samples: the window's, not the run's
    # the window's factors against the run's: measured 117 against 1208
    assert est.book.count() < 150 and est.factor_count() > 1000
    assert len(res.trajectory) == est.n_states       # marginalized states keep their estimate
    t = [x[0] for x in res.trajectory]
    assert t == sorted(t)


@pytest.mark.slow
def test_fixed_lag_online_accuracy_matches_the_full_history(sim120):
    ref = Reference.from_truth(sim120.truth)
    rms = {}
    for sm in ("full", "fixed_lag"):
        r = run(sim120.rig, sim120.measurements, smoother=sm)
        t, p, R, C = r.online()
        rms[sm] = error_stats(t, p, ref, R, C)
    # measured 120 s: 1.12 m both
    assert rms["fixed_lag"].rms_m < 1.05 * rms["full"].rms_m
    assert rms["fixed_lag"].nees_mean < 5.0


@pytest.mark.slow
def test_the_readout_is_the_window_marginal():
    """The solution's covariance, read from iSAM2's Bayes tree, equals the marginal
    of the window's whole graph (its factors and marginals at their linearization
    point) computed afresh, with seven sensors, cameras included."""
    import gtsam
    from benchmarks.bench import _scenario
    sim = simulate(_scenario("scenario1", 30.0, 21))   # seven sensors, cameras included
    est = Estimator(sim.rig)
    est.run([m for m in sim.measurements if m.t_arrival < 29.5])
    s = est.solver.latest_solved()
    b = est.backend
    ref = gtsam.Marginals(b.factors(), b.linearization_point()).marginalCovariance(s.pose)
    got = b.marginal_covariance(s.pose)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-12)
    assert est.solutions[-1].position_cov is not None


def test_a_reading_older_than_the_window_is_rejected(sim120):
    rig = sim120.rig.model_copy(update={"estimator": sim120.rig.estimator.model_copy(update={"max_delay_s": 60.0})})
    est = Estimator(rig)
    ms = [m for m in sim120.measurements if m.t_arrival <= 60.0]
    for m in ms:
        est.process(m)
    est.process(Measurement.make("gps", 30.0, [0.0, 0.0, 0.0], t_arrival=60.0))   # 30 s late, lag 10 s
    assert est.rejections[("gps", "older than the fixed-lag window")] == 1


def test_a_lag_shorter_than_a_latency_is_refused(sim120):
    sensors = [s.model_copy(update={"latency_s": 12.0}) if s.id == "gps" else s for s in sim120.rig.sensors]
    rig = sim120.rig.model_copy(update={"sensors": sensors})
    with pytest.raises(ValueError, match="lag_s"):
        Estimator(rig)
    Estimator(rig, smoother="full")   # the full history has no window


def test_predict_propagates_the_imu_between_updates(sim120):
    est = Estimator(sim120.rig)
    for m in sim120.measurements:
        if m.t_arrival > 50.05:
            break
        est.process(m)
    last = est.solutions[-1]
    p = est.predict(50.05)
    assert p.from_t == last.t and p.t == 50.05
    R, pos, vel = sim120.truth.at(50.05)
    assert np.linalg.norm(p.pose.translation() - pos) < 3.0       # the online error is ~1 m
    assert np.linalg.norm(p.velocity - vel) < 0.5
    # the covariance grows from the solved state's
    assert np.trace(p.position_cov) > np.trace(last.position_cov)
    assert np.all(np.linalg.eigvalsh(p.covariance) > 0)
    with pytest.raises(ValueError, match="before the latest solved state"):
        est.predict(last.t - 1.0)


@pytest.mark.slow
def test_smart_factors_do_not_freeze_the_window_poses():
    """iSAM2's fixed-lag smoother never relinearizes a variable of a marginal
    factor again. A smart factor marginalized whole would tie every pose that
    saw its track into the marginal (cameras scenario, seed 16: all 41 poses of
    the window frozen at 136 s, then divergence); trimmed at the window edge,
    only the state after the leaving one is (the IMU chain's separator)."""
    import gtsam
    from benchmarks.experiments.features import _set_selection
    from allsource.sim.scenario import load_scenario, simulate
    sc = load_scenario("cameras")
    # without the refresh, which would hide what stays frozen between two of them
    sc = _set_selection(sc.model_copy(update={"seed": 16, "route": sc.route.model_copy(
        update={"duration_s": 40.0}), "estimator": sc.estimator.model_copy(update={"refresh_frozen": False})}),
        False)
    res = simulate(sc)
    est = Estimator(res.rig)
    worst, n = 0, 0
    logging.disable(logging.CRITICAL)
    try:
        for m in res.measurements:
            if est.process(m):
                frozen = est.backend.frozen()
                worst = max(worst, sum(chr(gtsam.Symbol(k).chr()) == "x" for k in frozen))
                n += 1
    finally:
        logging.disable(logging.NOTSET)
    trimmed = sum(p.engine.dropped_observations for p in est.plugins.values() if hasattr(p, "engine"))
    assert n >= 35
    assert worst <= 2, worst        # untrimmed: 7 in these 40 s (measured)
    assert trimmed > 0
