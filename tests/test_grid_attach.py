"""Readings attached to the estimator's grid (rig `attach: grid`, the barometer's default)."""

import gtsam
import numpy as np
import pytest

from attach_support import online_stats, runs_in_both_orders, short_route, with_attach

from allsource.api import Reject, StateKeys
from allsource.estimator import Estimator
from allsource.measurement import Measurement
from allsource.rig import parse_rig
from allsource.sensors.barometer import BarometerSensor, height_to_pressure_pa

SENSORS = ["imu", "gps", "baro", "compass", "odom"]
ALT0 = 30.0   # the demo's origin


def _demo(seconds):
    return short_route("demo", seconds, SENSORS)


def _baro(rig, mode):
    return with_attach(rig, "baro", mode)


def _online_rms(est, truth):
    return online_stats(est, truth).rms_m


class _Ctx:
    """A FactorContext for one reading attached `dt` after its state."""

    def __init__(self, dt, estimate):
        self.s = StateKeys(0, 10.0, gtsam.symbol("x", 0), gtsam.symbol("v", 0))
        self.dt, self._estimate = dt, estimate

    def state(self, t):
        return self.s

    def offset(self, t):
        return self.dt

    def estimate(self, state):
        return self._estimate

    def bias_key(self, sensor_id, state):
        return gtsam.symbol("h", 1)


def _plugin():
    rig = parse_rig({"origin": {"lat_deg": 40.0, "lon_deg": -74.0, "alt_m": ALT0},
                     "sensors": [{"id": "imu", "type": "imu", "rate_hz": 100},
                                 {"id": "baro", "type": "barometer", "rate_hz": 5}]})
    return BarometerSensor(rig.sensors[1], rig)


def test_the_height_is_carried_over_the_offset_by_the_vertical_velocity():
    """A reading 0.4 s after its state, climbing at 2 m/s: the factor says the state was
    0.8 m lower than the reading's height."""
    plugin = _plugin()
    m = Measurement("baro", 10.4, 10.4, np.array([height_to_pressure_pa(ALT0 + 12.0)]))
    ctx = _Ctx(0.4, (gtsam.Pose3(), np.array([1.0, 0.0, 2.0])))
    [f] = plugin.factors(m, ctx)
    v = gtsam.Values()
    v.insert(ctx.bias_key("baro", ctx.s), 0.0)
    for z, zero in ((12.0 - 0.8, True), (12.0, False)):
        v.insert(ctx.s.pose, gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, z])))
        assert (f.error(v) < 1e-12) == zero, (z, f.error(v))
        v.erase(ctx.s.pose)
    # at no offset there is nothing to bridge; without an estimate the reading is refused, counted
    [f0] = plugin.factors(m, _Ctx(0.0, None))
    v.insert(ctx.s.pose, gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 12.0])))
    assert f0.error(v) < 1e-12
    with pytest.raises(Reject, match="no estimate to bridge"):
        plugin.factors(m, _Ctx(0.4, None))


@pytest.mark.slow
def test_the_barometer_on_the_grid_makes_no_state_and_keeps_the_accuracy():
    sim = _demo(120.0)
    grid, own = Estimator(sim.rig), Estimator(_baro(sim.rig, "own_state"))
    for est in (grid, own):
        est.run(sim.measurements)
        assert not est.rejections
    # a state a second (the GPS's, which the compass and odometer share) against one per 5 Hz reading
    assert grid.n_states == 121 and own.n_states == 601, (grid.n_states, own.n_states)
    assert grid.factor_count("barometer") == own.factor_count("barometer") == 601
    # measured 120 s: online RMS 1.123 m against 1.121 m
    a, b = _online_rms(grid, sim.truth), _online_rms(own, sim.truth)
    assert a < 1.01 * b, (a, b)


def test_the_full_history_keeps_a_state_per_reading():
    """Its estimate depends on what has arrived, so a bridge reading it would too."""
    sim = _demo(10.0)
    est = Estimator(sim.rig, smoother="full")
    est.run(sim.measurements)
    assert est.n_states == 51, est.n_states


@pytest.mark.slow
def test_grid_attachment_does_not_depend_on_the_arrival_order():
    """A grid reading waits until the horizon is half a state interval past it, and its
    bridge reads an estimate that the fixed lag's commits, stopped at the data horizon,
    make the same whatever the order."""
    r_in, r_d, gap = runs_in_both_orders(_demo(40.0), 2.0, seed=5)
    assert not r_in.rejections and not r_d.rejections
    assert r_in.estimator.n_states == r_d.estimator.n_states == 41
    assert gap < 1e-6


def test_a_sensor_that_cannot_bridge_is_refused_the_grid():
    with pytest.raises(ValueError, match="compass.*cannot attach"):
        Estimator(with_attach(_demo(5.0).rig, "compass", "grid"))
