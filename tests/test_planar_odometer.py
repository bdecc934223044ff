"""The planar twist odometer (vx, vy, wz): a ground robot without an IMU."""

import gtsam
import numpy as np
import pytest

from aiding_scenarios import rms, run, scenario
from allsource.measurement import Measurement
from allsource.sensors.planar_odometer import PlanarOdometerSensor
from allsource.sim.scenario import simulate

PODO = {"id": "podo", "type": "planar_odometer", "rate_hz": 10,
        "noise": {"sigma_v_mps": 0.05, "sigma_wz_radps": 0.005}}
GPS = {"id": "gps", "type": "gps", "rate_hz": 1, "noise": {"sigma_h": 2.0}}


@pytest.fixture(scope="module")
def drive():
    sc = scenario([PODO, GPS], duration_s=120.0, seed=11)
    # a flat city: the odometer holds the robot to its plane (the demo's 3 m hills pitch 1.5 deg);
    # without an IMU the constant-velocity model's white acceleration must allow the car's
    # turns (the default 0.5 m/s^2/sqrt(Hz) fought them: 27 m off against a 2 m sigma)
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"hill_amplitude_m": 0.0}),
                               "estimator": sc.estimator.model_copy(update={"cv_accel_sigma": 3.0})})
    return simulate(sc)


@pytest.mark.slow
def test_twist_odometry_and_gps_without_an_imu(drive):
    """GPS + the twist odometer, no IMU, 120 s of a flat city drive: RMS 0.83 m,
    95 % of the headings within 1.3 deg (measured), real-time factor about 100:
    the heading comes from the turn rate, which the speed-only odometer lacks."""
    est, e = run(drive, ["podo", "gps"])
    assert not est.rejections and not est.failed_updates
    assert rms(e["pos"]) < 1.2, rms(e["pos"])
    yaw = np.degrees(np.abs(e["rot"][:, 2]))
    assert np.percentile(yaw, 95) < 3.0, yaw.max()


@pytest.mark.slow
def test_dead_reckoning_is_covered_by_its_covariance(drive):
    """The twist odometer alone after 120 s (780 m): the error is inside 3 sigma
    (measured 4.5 m against sigmas 2.4 / 5.9 m east / north; a state per reading: 6.7 m
    against 1.6 / 4.1 m)."""
    est, e = run(drive, ["podo"])
    sig = np.sqrt(np.diag(est.solutions[-1].position_cov))
    assert np.all(np.abs(e["pos"][-1]) <= 3 * sig), (e["pos"][-1], sig)
    assert np.linalg.norm(e["pos"][-1]) < 20.0


def test_integration_is_the_arc_of_a_constant_twist():
    """A state per reading: exp makes the relative pose Pose2.Expmap(twist dt);
    earlier_frame v dt and wz dt."""
    from allsource.rig import parse_rig
    for mode in ("exp", "earlier_frame"):
        rig = parse_rig({"sensors": [{**PODO, "attach": "own_state", "params": {"integration": mode}}]})
        p = PlanarOdometerSensor(rig.sensors[0], rig)

        class Ctx:
            def state(self, t):
                return type("S", (), {"index": int(round(t * 10)), "pose": gtsam.symbol("x", int(round(t * 10)))})()
        p.factors(Measurement.make("podo", 1.0, [1.0, 0.0, 1.0]), Ctx())
        f, = p.factors(Measurement.make("podo", 2.0, [1.0, 0.0, 1.0]), Ctx())
        d = f.measured()
        want = gtsam.Pose2.Expmap(np.array([1.0, 0.0, 1.0])) if mode == "exp" else gtsam.Pose2(1.0, 0.0, 1.0)
        assert d.x() == pytest.approx(want.x()) and d.y() == pytest.approx(want.y())
        assert d.rotation().yaw() == pytest.approx(want.theta())


def test_implausible_readings_are_refused():
    from allsource.rig import parse_rig
    rig = parse_rig({"sensors": [PODO]})
    p = PlanarOdometerSensor(rig.sensors[0], rig)
    assert "max_speed_mps" in p.check(Measurement.make("podo", 1.0, [300.0, 0.0, 0.0]))
    assert "deg/s?" in p.check(Measurement.make("podo", 1.0, [1.0, 0.0, 57.0]))
    assert p.check(Measurement.make("podo", 1.0, [1.0, 0.2, 0.3])) is None
