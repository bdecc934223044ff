"""High-rate aiding readings attached to the nearest state (rig `attach`)."""

import pytest

from attach_support import online_stats, runs_in_both_orders, short_route, with_attach

from allsource.estimator import Estimator

SENSORS = ["imu", "mag", "compass", "odom"]


def _sim(seconds=60.0):
    return short_route("scenario2", seconds, SENSORS, schedule={})


def _attach(rig, mode):
    return with_attach(rig, "mag", mode)


def _online(est, truth):
    return online_stats(est, truth)


@pytest.mark.slow
def test_magnetometer_costs_no_state_and_gives_the_same_answer():
    sim = _sim()
    near = Estimator(sim.rig)
    own = Estimator(_attach(sim.rig, "own_state"))
    for est in (near, own):
        est.run(sim.measurements)
    # 10 Hz fixes: one state each (own_state); within 0.15 s of the 1 Hz states of the others or
    # of each other, they share (measured 60 s: 601 states against 301)
    assert own.n_states > 550 and near.n_states < 0.55 * own.n_states, (own.n_states, near.n_states)
    assert near.factor_count("magnetometer") == own.factor_count("magnetometer") > 500
    # the velocity-bridged fix says what a state of its own said: measured RMS 3.32 m against
    # 3.30 m, NEES 8.6 both, largest difference of the solutions 0.86 m (the mixture's choice
    # of peak amplifies small differences)
    a, b = _online(near, sim.truth), _online(own, sim.truth)
    assert a.rms_m < 1.02 * b.rms_m, (a, b)
    assert abs(a.nees_mean - b.nees_mean) < 0.5, (a, b)


@pytest.mark.slow
def test_nearest_attachment_does_not_depend_on_the_arrival_order():
    """A reading waits until every state within nearest_state_s of it is known."""
    r_in, r_d, gap = runs_in_both_orders(_sim(40.0), 0.5, seed=3)
    assert not r_in.rejections and not r_d.rejections
    assert gap < 1e-6


def test_a_sensor_that_cannot_bridge_is_refused_nearest():
    with pytest.raises(ValueError, match="odom.*cannot attach"):
        Estimator(with_attach(_sim(5.0).rig, "odom", "nearest"))
