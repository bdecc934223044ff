"""estimator.planar: every state's height, roll and pitch held to a plane
(ground robots and 2D data)."""

import gtsam
import numpy as np
import pytest

from aiding_scenarios import rms, run, scenario
from allsource.factors.planar import plane_error
from allsource.rig import Planar, RigError, parse_rig
from allsource.sim.scenario import simulate
from conftest import numerical_jacobians


@pytest.mark.parametrize("yaw", [0.3, 2.5, -3.0])
def test_plane_error_jacobian_and_heading_independence(yaw):
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(yaw, 0.05, -0.03), np.array([3.0, -2.0, 0.4]))
    J = [None]
    e = plane_error(pose, 0.1, J)
    np.testing.assert_allclose(J[0], numerical_jacobians(lambda p: plane_error(p, 0.1), [pose])[0], atol=1e-7)
    # the same tilt gives the same error whatever the heading (a Pose3 prior's chart would mix them)
    level = gtsam.Pose3(gtsam.Rot3.Ypr(yaw, 0.0, 0.0), np.array([3.0, -2.0, 0.1]))
    np.testing.assert_allclose(plane_error(level, 0.1), 0.0, atol=1e-12)
    assert e[2] == pytest.approx(0.3)


def test_the_setting_is_checked():
    rig = parse_rig({"estimator": {"planar": {"z_m": 1.5}}, "sensors": [{"id": "gps", "type": "gps", "rate_hz": 1}]})
    assert rig.estimator.planar == Planar(z_m=1.5, z_sigma_m=0.01, tilt_sigma_deg=0.1)
    with pytest.raises(RigError, match="z_sigma_m"):
        parse_rig({"estimator": {"planar": {"z_sigma_m": -1}}, "sensors": [{"id": "gps", "type": "gps", "rate_hz": 1}]})


@pytest.mark.slow
def test_a_ground_robot_without_an_imu_stays_on_its_plane():
    """GPS + wheel speed + compass, no IMU, a flat 120 s drive: without the plane
    height and tilt are free (measured vertical RMS 1.74 m, roll/pitch up to 75 deg,
    horizontal 2.72 m); with it vertical 5e-5 m, tilt 0.002 deg and horizontal 1.88 m."""
    sensors = [{"id": "gps", "type": "gps", "rate_hz": 1, "noise": {"sigma_h": 2.0}},
               {"id": "odo", "type": "odometer", "rate_hz": 10, "noise": {"sigma_mps": 0.1}},
               {"id": "cmp", "type": "compass", "rate_hz": 1, "noise": {"sigma_deg": 3.0}}]
    sc = scenario(sensors, duration_s=120.0, seed=11)
    out = {}
    for pl in (None, Planar()):
        s2 = sc.model_copy(update={"route": sc.route.model_copy(update={"hill_amplitude_m": 0.0}),
                                   "estimator": sc.estimator.model_copy(update={"planar": pl})})
        est, e = run(simulate(s2), ["gps", "odo", "cmp"])
        assert not est.rejections
        out[pl is not None] = (rms(e["pos"][:, :2]), rms(e["pos"][:, 2:]), np.degrees(np.abs(e["rot"][:, :2])).max())
    (h0, v0, t0), (h1, v1, t1) = out[False], out[True]
    assert v0 > 1.0 and t0 > 10.0                    # free without the plane
    assert v1 < 0.01 and t1 < 0.05 and h1 < 0.8 * h0
