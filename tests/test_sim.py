"""The simulator: deterministic, realistic, and honest about what it emits."""

import numpy as np
import pytest

from allsource.sim.scenario import load_scenario, simulate
from allsource.sim_api import SimSettings


def _short(seconds=60, **sensor_sim):
    sc = load_scenario("demo")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": seconds})})
    for s in sc.sensors:
        if s.id in sensor_sim:
            s.sim = SimSettings(**sensor_sim[s.id])
    return sc


@pytest.mark.slow
def test_deterministic_for_a_seed():
    a, b = simulate(_short()), simulate(_short())
    assert len(a.measurements) == len(b.measurements)
    assert all(x.sensor_id == y.sensor_id and x.t_arrival == y.t_arrival and np.array_equal(x.value, y.value)
               for x, y in zip(a.measurements, b.measurements))
    c = simulate(_short().model_copy(update={"seed": 99}))
    assert not np.array_equal(a.truth.p, c.truth.p)


@pytest.mark.slow
def test_demo_route_is_a_city_drive():
    sim = simulate(load_scenario("demo"), ["imu"])
    tr = sim.truth
    speed = np.linalg.norm(tr.v, axis=1)
    yaw_rate = np.abs(tr.gyro[:, 2])
    assert 390 <= tr.duration <= 410 and 2000 < tr.distance() < 4500  # measured 3.0 km
    assert np.mean(speed < 0.05) > 0.05            # stops at intersections (measured ~11 % of the time)
    assert np.sum(np.diff((yaw_rate > 0.2).astype(int)) == 1) >= 6  # several turns
    assert speed.max() < 12.0 and np.abs(tr.specific_force[:, 1]).max() < 3.0  # gentle lateral accel


def test_noise_free_imu_reproduces_the_truth():
    """The truth is integrated from ideal IMU samples held over each 10 ms step:
    a perfect IMU, preintegrated by GTSAM, predicts it to well under a millimetre."""
    import gtsam
    from allsource.sensors.imu import ImuMotionModel, ImuNoiseParams
    sim = simulate(_short(30), ["imu"])
    tr = sim.truth
    m = ImuMotionModel(ImuNoiseParams(accel_noise_density=1e-3, gyro_noise_density=1e-4, accel_bias_rw=1e-4,
                                      gyro_bias_rw=1e-6, gravity=tr.gravity), None, 0.5, 0.1)
    for t, f, w in zip(tr.t, tr.specific_force, tr.gyro):
        m.add_sample(t, f, w)
    pose0 = gtsam.Pose3(gtsam.Rot3(tr.R[0]), tr.p[0])
    pose, vel, _, _ = m.propagate(pose0, tr.v[0], (gtsam.imuBias.ConstantBias(),), 0.0, 25.0)
    R, p, v = tr.at(25.0)
    # measured: 0.28 mm and 0.16 mm/s after 25 s and 176 m (GTSAM's step differs from ours at second order)
    assert np.linalg.norm(pose.translation() - p) < 1e-3
    assert np.linalg.norm(vel - v) < 1e-3
    assert np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(R.T @ pose.rotation().matrix()))) < 1e-4  # measured 5e-6 rad


def test_dropouts_and_latency():
    sc = _short(30, gps={"dropouts": [[10.0, 20.0]], "latency": "uniform"})
    sc.sensors[1].latency_s = 0.8
    sim = simulate(sc, ["imu", "gps"])
    gps = [m for m in sim.measurements if m.sensor_id == "gps"]
    assert not any(10.0 <= m.t_valid < 20.0 for m in gps) and len(gps) == 21
    lat = np.array([m.t_arrival - m.t_valid for m in gps])
    assert lat.min() >= 0 and lat.max() <= 0.8 and lat.std() > 0.1
    ta = [m.t_arrival for m in sim.measurements]
    assert ta == sorted(ta)
