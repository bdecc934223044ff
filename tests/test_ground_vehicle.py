"""A ground vehicle whose road height is not known: its vertical speed held near
zero (estimator.vertical_speed_sigma_mps) and the motion model's up axis
accelerating less than the horizontal ones (estimator.cv_up_accel_sigma)."""

import gtsam
import numpy as np
import pytest

from aiding_scenarios import rms, run, scenario
from allsource.api import StateKeys
from allsource.factors.motion import cv_noise
from allsource.motion.constant_velocity import ConstantVelocityModel
from allsource.rig import EstimatorConfig, RigError, parse_rig
from allsource.sim.scenario import simulate

GPS = [{"id": "gps", "type": "gps", "rate_hz": 1}]


def test_the_settings_are_checked():
    rig = parse_rig({"estimator": {"vertical_speed_sigma_mps": 0.3, "cv_up_accel_sigma": 0.2}, "sensors": GPS})
    assert rig.estimator.vertical_speed_sigma_mps == 0.3 and rig.estimator.cv_up_accel_sigma == 0.2
    off = parse_rig({"sensors": GPS}).estimator
    assert off.vertical_speed_sigma_mps is None and off.cv_up_accel_sigma is None and off.state_constraints() == []
    for key in ("vertical_speed_sigma_mps", "cv_up_accel_sigma"):
        for bad in (0, -0.5):
            with pytest.raises(RigError, match=key):
                parse_rig({"estimator": {key: bad}, "sensors": GPS})


def test_the_vertical_speed_prior_holds_the_up_component_only():
    (prior,) = EstimatorConfig(vertical_speed_sigma_mps=0.5).state_constraints()
    s = StateKeys(2, 0.0, gtsam.symbol("x", 2), gtsam.symbol("v", 2))
    f = prior(s)
    assert isinstance(f, gtsam.PriorFactorVector) and list(f.keys()) == [s.vel]
    v = gtsam.Values()
    v.insert(s.vel, np.array([12.0, -7.0, 0.4]))
    assert f.error(v) == pytest.approx(0.5 * (0.4 / 0.5) ** 2)       # east and north cost nothing
    # its information is on the up axis alone
    info = f.linearize(v).information()
    np.testing.assert_allclose(info, np.diag([0.0, 0.0, 4.0]), atol=1e-12)


def test_the_up_axis_has_its_own_white_acceleration():
    dt, rot = 0.7, 0.1
    iso = cv_noise(dt, 2.0, rot).covariance()
    # one density for every axis: the same matrix as three equal ones, to the bit
    assert np.array_equal(iso, cv_noise(dt, np.array([2.0, 2.0, 2.0]), rot).covariance())
    model = ConstantVelocityModel(2.0, rot, up_accel_density=0.3)
    up = cv_noise(dt, model.accel_density, rot).covariance()
    z, e = [3 + 2, 6 + 2], [3, 6]        # the up and east rows of position and velocity
    np.testing.assert_allclose(up[np.ix_(z, z)], iso[np.ix_(z, z)] * (0.3 / 2.0) ** 2, rtol=1e-9)
    np.testing.assert_array_equal(up[np.ix_(e, e)], iso[np.ix_(e, e)])
    assert ConstantVelocityModel(2.0, rot).accel_density == 2.0


@pytest.mark.slow
def test_a_car_without_an_imu_keeps_its_height_from_poor_vertical_fixes():
    """GPS whose vertical sigma is 15 m (an urban canyon's geometry) on a hilly 120 s
    drive (3 m hills, 700 m long), no IMU: the vertical-speed prior and the quieter up
    axis hold the height without knowing it. Measured vertical RMS 7.66 m free, 2.17 m
    held; horizontal 2.45 m both."""
    sensors = [{"id": "gps", "type": "gps", "rate_hz": 1, "noise": {"sigma_h": 2.0, "sigma_v": 15.0}}]
    sc = scenario(sensors, duration_s=120.0, seed=11)
    out = {}
    for held in (False, True):
        upd = {"vertical_speed_sigma_mps": 0.3, "cv_up_accel_sigma": 0.3} if held else {}
        s2 = sc.model_copy(update={"estimator": sc.estimator.model_copy(update=upd)})
        est, e = run(simulate(s2), ["gps"])
        assert not est.rejections
        out[held] = (rms(e["pos"][:, :2]), rms(e["pos"][:, 2:]))
    (h0, v0), (h1, v1) = out[False], out[True]
    assert v1 < 0.4 * v0 and h1 < 1.02 * h0
