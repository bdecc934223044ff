"""The aiding sensors of the paper's Fig. 2 beyond the first five, end to end
on short simulated drives (demo IMU, 90 s, fixed seeds), plus robust losses
for every sensor type and bad-input handling.

Measured values quoted in the comments come from these exact seeds."""

from __future__ import annotations

import dataclasses
import logging
import math

import gtsam
import numpy as np
import pytest

from aiding_scenarios import rms, run, scenario
from allsource.estimator import Estimator
from allsource.measurement import Measurement
from allsource.noise.robust import robust_names
from allsource.rig import RigError, parse_rig
from allsource.sensors.barometer import height_to_pressure_pa
from allsource.api import SensorPlugin, StateKeys
from allsource.registry import default_registry
from allsource.sim.scenario import simulate

AIDING = {
    "pr": {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0},
           "extrinsic": {"translation": [0.5, 0.0, 1.2]}},
    "dr": {"id": "dr", "type": "delta_range", "rate_hz": 1, "noise": {"sigma_mps": 0.05},
           "params": {"clock": "pr"}},
    "tdoa": {"id": "tdoa", "type": "tdoa", "rate_hz": 1, "noise": {"sigma_m": 1.0}},
    "rng": {"id": "rng", "type": "ranging", "rate_hz": 1, "noise": {"sigma_m": 0.5}},
    "lidar": {"id": "lidar", "type": "lidar2d", "rate_hz": 1},
    "planes": {"id": "planes", "type": "planes", "rate_hz": 1},
    "mag": {"id": "mag", "type": "magnetometer", "rate_hz": 1},
    "incl": {"id": "incl", "type": "inclinometer", "rate_hz": 1},
    "odom": {"id": "odom", "type": "odometer", "rate_hz": 1, "noise": {"sigma_mps": 0.1}},
}


@pytest.fixture(scope="module")
def drive():
    """One 90 s drive with every aiding sensor, and its IMU-only errors."""
    res = simulate(scenario(list(AIDING.values()), duration_s=90.0, seed=11))
    _, imu_only = run(res, ["imu"])
    return res, imu_only


def _horiz(e):
    return rms(e["pos"][:, :2])


# (sensor, what it observes, metric, measured IMU-only -> with the sensor, max ratio allowed);
# the value with the sensor must also stay within 2x of the measured one
CASES = [
    ("pr", "3D position", lambda e: rms(e["pos"]), "60.8 -> 2.5 m", 0.2),
    ("dr", "velocity", lambda e: rms(e["vel"]), "1.77 -> 0.04 m/s", 0.2),
    ("tdoa", "horizontal position", _horiz, "55.5 -> 0.59 m", 0.2),
    ("rng", "horizontal position", _horiz, "55.5 -> 0.28 m", 0.2),
    ("lidar", "horizontal position", _horiz, "55.5 -> 1.5 m", 0.2),
    ("planes", "horizontal position", _horiz, "55.5 -> 0.66 m", 0.2),
    ("planes", "yaw", lambda e: rms(e["rot"][:, 2]), "0.21 -> 0.05 deg", 0.5),
    ("mag", "3D position", lambda e: rms(e["pos"]), "60.8 -> 1.9 m", 0.2),
    ("incl", "roll and pitch", lambda e: rms(e["rot"][:, :2]), "0.184 -> 0.043 deg", 0.5),
]


@pytest.mark.parametrize("sid,what,metric,measured,ratio", CASES, ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_adding_the_sensor_to_imu_lowers_the_error_it_observes(drive, sid, what, metric, measured, ratio, caplog):
    res, imu_only = drive
    with caplog.at_level(logging.ERROR):
        est, e = run(res, ["imu", sid])
    assert not [k for k in est.rejections if k[0] == sid], est.rejections
    base, with_it = metric(imu_only), metric(e)
    assert with_it < ratio * base, f"{what}: IMU only {base:.3f}, with {sid} {with_it:.3f} (measured {measured})"
    # and within 2x of the measured value: the ratio alone would pass a sensor that got 10x worse
    measured_with = float(measured.split("->")[1].split()[0])
    assert with_it < 2.0 * measured_with, f"{what} with {sid}: {with_it:.3f} (measured {measured})"


@pytest.mark.slow
def test_gps_outliers_robust_loss():
    """5 % of the GPS fixes (5 of 91, simulator option outlier_rate) moved
    50-500 m: with a Cauchy loss the RMS stays within 1.5x the clean-data RMS
    (measured 1.39 vs 1.49 m); without a robust loss it is far worse
    (measured 23.9 m)."""
    gps = {"id": "gps", "type": "gps", "rate_hz": 1, "noise": {"sigma_h": 2.0, "sigma_v": 2.0},
           "extrinsic": {"translation": [0.5, 0.0, 1.2]}}
    out = {"truth": {"outlier_rate": 0.05, "outlier_m": [50.0, 500.0]}}
    clean = simulate(scenario([gps], duration_s=90.0, seed=11))
    bad = simulate(scenario([{**gps, "sim": out}], duration_s=90.0, seed=11))
    robust = simulate(scenario([{**gps, "sim": out, "robust": {"kind": "cauchy", "threshold": 2.3849}}],
                               duration_s=90.0, seed=11))
    g0 = [m for m in clean.measurements if m.sensor_id == "gps"]
    g1 = [m for m in bad.measurements if m.sensor_id == "gps"]
    moved = [np.linalg.norm(a.value - b.value) for a, b in zip(g0, g1)]
    moved = [d for d in moved if d > 0]
    assert len(g0) == 91 and len(moved) == 5 and 50 <= min(moved) and max(moved) <= 500
    r_clean = rms(run(clean, ["imu", "gps"])[1]["pos"])
    # without the innovation gate, which refuses most of these outliers on its own (RMS 4.05 m)
    nogate = bad.rig.model_copy(update={"estimator": bad.rig.estimator.model_copy(
        update={"innovation_gate_sigmas": None})})
    r_plain = rms(run(dataclasses.replace(bad, rig=nogate), ["imu", "gps"])[1]["pos"])
    r_rob = rms(run(robust, ["imu", "gps"])[1]["pos"])
    assert r_rob <= 1.5 * r_clean, (r_clean, r_rob)
    assert r_plain > 5 * r_clean, (r_clean, r_plain)  # measured 16x


@pytest.mark.slow
def test_pseudorange_nlos_outliers_robust_loss():
    """5 % of the pseudo-ranges delayed 50-500 m (NLOS): Cauchy keeps the RMS
    near the clean one (measured 2.89 vs 2.52 m), plain least squares does
    not (measured 38.1 m)."""
    pr = {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0}}
    out = {"truth": {"outlier_rate": 0.05, "outlier_m": [50.0, 500.0]}}
    clean = simulate(scenario([pr], duration_s=90.0, seed=11))
    bad = simulate(scenario([{**pr, "sim": out}], duration_s=90.0, seed=11))
    robust = simulate(scenario([{**pr, "sim": out, "robust": {"kind": "cauchy", "threshold": 2.3849}}],
                               duration_s=90.0, seed=11))
    r_clean = rms(run(clean, ["imu", "pr"])[1]["pos"])
    r_gate = rms(run(bad, ["imu", "pr"])[1]["pos"])
    r_plain = rms(run(_ungated(bad), ["imu", "pr"])[1]["pos"])
    r_rob = rms(run(robust, ["imu", "pr"])[1]["pos"])
    assert r_rob <= 1.5 * r_clean, (r_clean, r_rob)
    # the innovation gate alone, with the receiver clock predicted with the state: measured 2.65 m
    assert r_gate <= 1.2 * r_clean, (r_clean, r_gate)
    assert r_plain > 5 * r_clean, (r_clean, r_plain)  # measured 15x


def _ungated(res):
    """The simulated run with its rig's innovation gate off."""
    return dataclasses.replace(res, rig=res.rig.model_copy(update={"estimator": res.rig.estimator.model_copy(
        update={"innovation_gate_sigmas": None})}))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_pseudorange_mixture_on_clean_and_nlos_data(seed):
    """The adaptive mixture (params.mixture: true) on simulated pseudo-ranges:
    on clean data no worse than the Gaussian (measured 2.51/1.74/1.99 against
    2.56/1.74/1.92 m), with 5 % NLOS delays of 50-500 m near the clean figure
    (3.89/2.33/2.78 m) where plain least squares without the innovation gate
    gives 37-44 m."""
    pr = {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0}}
    out = {"truth": {"outlier_rate": 0.05, "outlier_m": [50.0, 500.0]}}
    mix = {"params": {"mixture": True}}
    r = {k: rms(run(gate(simulate(scenario([cfg], duration_s=90.0, seed=seed))), ["imu", "pr"])[1]["pos"])
         for k, cfg, gate in [("clean", pr, lambda r: r), ("clean_mix", {**pr, **mix}, lambda r: r),
                              ("nlos", {**pr, "sim": out}, _ungated),
                              ("nlos_mix", {**pr, "sim": out, **mix}, lambda r: r)]}
    assert r["clean_mix"] <= 1.05 * r["clean"], r
    assert r["nlos_mix"] <= 1.6 * r["clean"] and r["nlos_mix"] < 0.15 * r["nlos"], r


def test_magnetometer_converges_to_the_true_peak(drive):
    """IMU + odometer + magnetometer (20 peaks, 19 false within +-200 m):
    RMS 1.15 m measured (<= 5 m required); never captured by a false peak
    (max error measured 2.0 m; a false peak is tens of metres away)."""
    res, _ = drive
    _, e = run(res, ["imu", "odom", "mag"])
    d = np.linalg.norm(e["pos"], axis=1)
    assert rms(e["pos"]) <= 5.0
    assert d.max() < 10.0
    m = next(m for m in res.measurements if m.sensor_id == "mag")
    assert m.value.size == 60


def test_magnetometer_max_mixture_shares_the_e_step(drive):
    """noise.mixture_kind: max (the most likely peak only, through the E-step every
    mixture shares): a one-hot weight, and on the same drive it also stays on the
    true peak (measured RMS within 10 % of the EM mixture's)."""
    from allsource.noise.mixture import responsibilities
    means = np.array([[0.0, 0, 0], [30.0, 0, 0], [0, 40.0, 0]])
    L = np.eye(3) / 3.0
    w = responsibilities(np.array([1.0, 0, 0]), means, L, np.full(3, 0.95 / 3), 0.05, 100.0, "max")
    assert w.tolist() == [1.0, 0.0, 0.0]
    res, _ = drive
    _, e_sum = run(res, ["imu", "odom", "mag"])
    rig = res.rig.model_copy(update={"sensors": [
        s.model_copy(update={"noise": {**s.noise, "mixture_kind": "max"}}) if s.id == "mag" else s
        for s in res.rig.sensors]})
    _, e_max = run(dataclasses.replace(res, rig=rig), ["imu", "odom", "mag"])
    assert np.linalg.norm(e_max["pos"], axis=1).max() < 10.0
    assert rms(e_max["pos"]) <= 1.1 * rms(e_sum["pos"]) + 0.1


def test_pseudorange_four_satellites():
    """Exactly the 4 highest satellites, sigma 2 m: RMS 3.88 m measured (<= 5 m)."""
    pr = {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 2.0},
          "sim": {"truth": {"satellites": 4}}}
    res = simulate(scenario([pr], duration_s=90.0, seed=11))
    per_epoch = {}
    for m in res.measurements:
        if m.sensor_id == "pr":
            per_epoch[m.t_valid] = per_epoch.get(m.t_valid, 0) + 1
    assert set(per_epoch.values()) == {4}
    _, e = run(res, ["imu", "pr"])
    assert rms(e["pos"]) <= 5.0


def test_pseudorange_single_satellite_still_helps(drive):
    """One satellite (number 17, elevation 41 deg, as in the paper's Scenario 2):
    3D RMS 60.8 -> 22.2 m, along its line of sight 27.7 -> 6.3 m (measured)."""
    res0, imu_only = drive
    pr = {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0},
          "sim": {"truth": {"satellites": [17]}}}
    res = simulate(scenario([pr], duration_s=90.0, seed=11))
    ms = [m for m in res.measurements if m.sensor_id == "pr"]
    assert len({m.t_valid for m in ms}) == len(ms)  # one reading per epoch
    _, e = run(res, ["imu", "pr"])
    assert rms(e["pos"]) < 0.6 * rms(imu_only["pos"])
    u = ms[0].value[1:4] / np.linalg.norm(ms[0].value[1:4])
    assert rms(e["pos"] @ u) < 0.4 * rms(imu_only["pos"] @ u)


@pytest.mark.slow
def test_delta_range_shares_the_pseudorange_clock(drive):
    """With params.clock the delta-range factors sit on the pseudo-range's
    clock blocks (no clock chain of its own), and together they beat either."""
    res, _ = drive
    est, e = run(res, ["imu", "pr", "dr"])
    # one clock block per epoch: 90 clock factors between 91 blocks and the first block's prior,
    # over the run (the fixed-lag window holds the last few)
    assert est.bias_keys("dr") == {} and est.factor_count("bias") == 91
    assert 5 <= len(est.bias_keys("pr")) <= 15
    _, e_pr = run(res, ["imu", "pr"])
    assert rms(e["vel"]) < 0.5 * rms(e_pr["vel"])  # measured 0.038 vs 0.26 m/s


def test_two_constellations_share_one_receiver_clock():
    """Constellation b (2 satellites) on constellation a's receiver clock
    (3 satellites), with a true inter-system bias of 30 m: one [bias, drift]
    chain for the receiver, a scalar bias chain for b (estimated 30.18 m), and
    a delta-range naming b's sensor lands on a's clock. On the same readings,
    a clock per constellation gives 4.08 m 3D RMS, the shared clock 2.19 m
    (measured, seed 12; 0.65 m with the Doppler)."""
    a = {"id": "pr_a", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0},
         "sim": {"truth": {"satellites": [20, 17, 16]}}}
    b = {"id": "pr_b", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0}, "params": {"clock": "pr_a"},
         "sim": {"truth": {"satellites": [13, 0], "inter_system_bias_m": 30.0}}}
    d = {"id": "dr", "type": "delta_range", "rate_hz": 1, "noise": {"sigma_mps": 0.05}, "params": {"clock": "pr_b"}}
    res = simulate(scenario([a, b, d], duration_s=90.0, seed=12))
    est, e = run(res, ["imu", "pr_a", "pr_b"])
    values = est.estimate_values()
    isb = [values.atVector(k) for k in est.bias_keys("pr_b").values()]
    assert all(v.shape == (1,) and abs(v[0] - 30.0) < 1.5 for v in isb), isb
    assert all(values.atVector(k).shape == (2,) for k in est.bias_keys("pr_a").values())
    own = res.rig.model_copy(update={"sensors": [s.model_copy(update={"params": {}}) if s.id == "pr_b" else s
                                                 for s in res.rig.sensors]})
    _, e_own = run(dataclasses.replace(res, rig=own), ["imu", "pr_a", "pr_b"])
    assert rms(e["pos"]) <= 3.0 and rms(e["pos"]) < 0.7 * rms(e_own["pos"]), (rms(e["pos"]), rms(e_own["pos"]))
    est_d, e_d = run(res, ["imu", "pr_a", "pr_b", "dr"])
    assert est_d.bias_keys("dr") == {} and rms(e_d["vel"]) < 0.05   # measured 0.032 m/s
    # 90 links and a prior on each of the two chains
    assert est_d.factor_count("bias") == 2 * 91


def test_a_receiver_clock_loop_is_refused():
    a = {"id": "pr_a", "type": "pseudorange", "rate_hz": 1, "params": {"clock": "pr_b"}}
    b = {"id": "pr_b", "type": "pseudorange", "rate_hz": 1, "params": {"clock": "pr_a"}}
    sc = scenario([a, b])
    rig = {k: v for k, v in sc.model_dump().items() if k not in ("seed", "route", "schedule")}
    rig["sensors"] = [{k: v for k, v in s.items() if k != "sim"} for s in rig["sensors"]]
    with pytest.raises(RigError, match=r"params.clock makes a loop \(pr_a -> pr_b -> pr_a\)"):
        parse_rig(rig, registry=default_registry())


# ------------------------------------------------------------------ lidar 2D
def _euler_jacobian(pose: gtsam.Pose3) -> np.ndarray:
    """d(x, y, z, yaw, pitch, roll) / d(body tangent [w, t]), numerically."""
    def f(p):
        ypr = p.rotation().ypr()
        return np.r_[p.translation(), ypr]
    J = np.zeros((6, 6))
    for k in range(6):
        d = np.zeros(6); d[k] = 1e-6
        J[:, k] = (f(pose.retract(d)) - f(pose.retract(-d))) / 2e-6
    return J


def test_lidar2d_leaves_altitude_roll_pitch_covariance_alone():
    """Two poses on a slope: the first known, the second with a prior
    independent in (x, y, z, yaw, pitch, roll). Adding the lidar factor
    shrinks x, y and yaw and leaves z, pitch, roll exactly as they were."""
    from allsource.factors.planar import planar_between_factor
    pi = gtsam.Pose3(gtsam.Rot3.Ypr(0.4, 0.05, -0.03), np.array([0.0, 0.0, 0.0]))
    pj = gtsam.Pose3(gtsam.Rot3.Ypr(0.55, 0.08, 0.04), np.array([9.0, 4.0, 0.6]))
    D = np.diag(np.square([2.0, 2.0, 1.0, 0.05, 0.02, 0.02]))  # x y z yaw pitch roll
    G = _euler_jacobian(pj)
    Gi = np.linalg.inv(G)

    def marginals(with_lidar):
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose3(1, pi, gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
        g.add(gtsam.PriorFactorPose3(2, pj, gtsam.noiseModel.Gaussian.Covariance(Gi @ D @ Gi.T)))
        if with_lidar:
            xy_i, xy_j = pi.translation()[:2], pj.translation()[:2]
            c, s = math.cos(0.4), math.sin(0.4)
            meas = np.r_[np.array([[c, s], [-s, c]]) @ (xy_j - xy_i), 0.15]
            g.add(planar_between_factor(1, 2, meas, gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.002]))))
        v = gtsam.Values(); v.insert(1, pi); v.insert(2, pj)
        S = gtsam.Marginals(g, v).marginalCovariance(2)
        return G @ S @ G.T

    before, after = marginals(False), marginals(True)
    np.testing.assert_allclose(np.diag(before), np.diag(D), rtol=1e-6)
    for k in (2, 4, 5):  # z, pitch, roll
        assert abs(after[k, k] / before[k, k] - 1) < 1e-6
    for k in (0, 1, 3):  # x, y, yaw: much better
        assert after[k, k] < 0.01 * before[k, k]


def test_lidar2d_in_the_estimator_barely_touches_altitude(drive):
    """End to end the lidar factor still carries no altitude information, but
    through the IMU (horizontal velocity <-> tilt <-> vertical channel) the
    last state's altitude variance moves a little: measured ratio 0.96 with
    IMU + lidar over IMU only, while the horizontal variance drops 8000x."""
    res, _ = drive
    est0, _ = run(res, ["imu"])
    est1, _ = run(res, ["imu", "lidar"])
    c0, c1 = est0.solutions[-1].position_cov, est1.solutions[-1].position_cov
    assert c1[2, 2] > 0.9 * c0[2, 2]
    assert np.trace(c1[:2, :2]) < 1e-2 * np.trace(c0[:2, :2])


# ------------------------------------------------------------------ robust losses, every type
class FakeCtx:
    """A FactorContext over a plain gtsam.Values: every state at the origin,
    level, at rest (so a chosen reading has a chosen residual)."""

    def __init__(self, plugins, rig):
        self.rig, self.plugins = rig, plugins
        self.values = gtsam.Values()
        self.py: dict[int, object] = {}
        self.states: dict[float, StateKeys] = {}
        self.bias: dict[tuple, int] = {}
        self.n = 0
        self.added: list = []

    def state(self, t):
        if t not in self.states:
            i = len(self.states)
            s = StateKeys(i, t, gtsam.symbol("x", i), gtsam.symbol("v", i))
            self.states[t] = s
            self.insert_value(s.pose, gtsam.Pose3())
            self.insert_value(s.vel, np.zeros(3))
        return self.states[t]

    def offset(self, t):
        return 0.0

    def bias_key(self, sid, s):
        k = self.bias.get((sid, s.index))
        if k is None:
            k = self.bias[(sid, s.index)] = self.new_key()
            self.insert_value(k, self.plugins[sid].bias_block().initial)
        return k

    def new_key(self, dim=3, persistent=False, gauge=None):
        self.n += 1
        return gtsam.symbol("z", self.n)

    def insert_value(self, key, v):
        self.py[key] = v
        v = float(v) if isinstance(v, (int, float)) else v
        if self.values.exists(key):
            self.values.update(key, v)
        else:
            self.values.insert(key, v)

    def estimate(self, s):
        return gtsam.Pose3(), np.zeros(3)

    def value(self, key):
        return self.py.get(key)

    # plugins that make their factors at the update (before_update)
    def add_factor(self, f, t=None):
        self.added.append(f)
        return f

    def remove_factor(self, h):
        if h is not None:
            self.added.remove(h)

    def in_window(self, s):
        return True


def _bad_readings(sid, alt0):
    """Readings with a residual of 10 sigma or more at a level pose at rest at the origin."""
    M = Measurement.make
    up = np.array([0.0, 0.0, 2e7])
    return {
        "gps": [M(sid, 1.0, [100.0, 0.0, 0.0])],
        "barometer": [M(sid, 1.0, [height_to_pressure_pa(alt0 + 100.0)])],
        "compass": [M(sid, 1.0, [1.0])],
        "odometer": [M(sid, 1.0, [10.0])],
        "pseudorange": [M(sid, 1.0, np.r_[2e7 + 500.0, up])],
        "delta_range": [M(sid, 1.0, np.r_[50.0, up, 0.0, 0.0, 0.0])],
        "tdoa": [M(sid, 1.0, [50.0, 100.0, 0, 0, -100.0, 0, 0])],
        "ranging": [M(sid, 1.0, [150.0, 100.0, 0.0, 0.0])],
        "lidar2d": [M(sid, 2.0, [1.0, 5.0, 0.0, 0.0])],
        "planes": [M(sid, 1.0, [3, 1.0, 0, 0, 5.0]), M(sid, 2.0, [3, 1.0, 0, 0, 6.0])],
        "magnetometer": [M(sid, 1.0, [30.0, 0.0, 0.0])],
        "inclinometer": [M(sid, 1.0, [0.2, 0.0])],
    }


TYPES = ["gps", "barometer", "compass", "odometer", "pseudorange", "delta_range", "tdoa", "ranging",
         "lidar2d", "planes", "magnetometer", "inclinometer"]


def _factor_error(type_name, robust):
    sensor = {"id": "s", "type": type_name, "rate_hz": 1.0}
    if type_name == "magnetometer":
        sensor["noise"] = {"null_weight": 0.0}  # a plain Gaussian on the one peak
    if robust is not None:
        sensor["robust"] = {"kind": robust, "threshold": 1.0}
    rig = parse_rig({"origin": {"lat_deg": 40.0, "lon_deg": -74.0, "alt_m": 30.0}, "sensors": [sensor]})
    plugin = default_registry().get(type_name)(rig.sensors[0], rig)
    ctx = FakeCtx({"s": plugin}, rig)
    factors = []
    for m in _bad_readings("s", 30.0)[type_name]:
        assert plugin.check(m) is None
        for t in plugin.times(m):
            ctx.state(t)
        factors = plugin.factors(m, ctx)  # the last reading's factors
    if type(plugin).before_update is not SensorPlugin.before_update:   # made at the update
        plugin.before_update(ctx, np.inf)
        factors = ctx.added[-1:] or factors
    for (sid, _), k in ctx.bias.items():  # clocks back to zero: keep the residual
        if type_name in ("pseudorange", "delta_range"):
            ctx.values.update(k, np.zeros(2))
    measured = [f for f in factors if not isinstance(f, gtsam.PriorFactorPoint3)]
    assert measured
    return measured, sum(f.error(ctx.values) for f in measured)


@pytest.mark.parametrize("type_name", TYPES)
def test_every_robust_kind_applies_to_every_sensor_type(type_name):
    _, plain = _factor_error(type_name, None)
    assert plain > 40.0  # 0.5 * (10 sigma)^2 at least
    for kind in robust_names():
        factors, err = _factor_error(type_name, kind)
        for f in factors:
            assert isinstance(f.noiseModel(), gtsam.noiseModel.Robust), (type_name, kind)
        assert err < 0.5 * plain, (type_name, kind, err, plain)


# ------------------------------------------------------------------ bad input
def test_bad_readings_are_rejected_with_a_reason(drive, caplog):
    res, _ = drive
    est = Estimator(res.rig.with_sensors(["imu", "pr", "dr", "lidar", "planes", "mag", "incl", "tdoa"]))
    M = Measurement.make
    bad = [M("pr", 0.5, [2e7, 1.0, 2.0, 3.0]),               # satellite at the origin
           M("dr", 0.5, np.zeros(8)),                         # wrong size
           M("lidar", 0.5, [0.7, 1.0, 0.0, 0.0]),             # t_prev after t_valid
           M("planes", 0.5, [1.5, 1.0, 0.0, 0.0, 3.0]),        # non-integer id
           M("planes", 0.5, [1, 2.0, 0.0, 0.0, 3.0]),          # normal not unit
           M("mag", 0.5, np.zeros(61)),                        # not 3D peaks
           M("mag", 0.5, np.zeros(63)),                        # 21 peaks
           M("incl", 0.5, [0.0, 2.0]),                         # pitch beyond 90 deg
           M("tdoa", 0.5, [500.0, 0, 0, 0, 10.0, 0, 0])]      # more than the baseline
    with caplog.at_level(logging.ERROR):
        for m in bad:
            est.process(m)
    assert sum(est.rejections.values()) == len(bad)
    assert all("plugin error" not in r for _, r in est.rejections)


def test_delta_range_clock_must_name_a_pseudorange_sensor():
    # the plugins are built once when the rig is read: the error comes at load, not mid-run
    with pytest.raises(RigError, match=r"sensors\.1 \(dr\): .*not a pseudorange"):
        parse_rig({"sensors": [{"id": "g", "type": "gps", "rate_hz": 1},
                               {"id": "dr", "type": "delta_range", "rate_hz": 1, "params": {"clock": "g"}}]},
                  registry=default_registry())


# ------------------------------------------------------------------ simulator options
def test_simulator_latency_dropout_and_valid_readings_for_every_new_type():
    """Every new type honours latency (uniform in [0, latency_s]) and dropout
    windows, and every reading it makes passes its plugin's own check."""
    sensors = []
    for d in AIDING.values():
        if d["type"] == "odometer":
            continue
        sensors.append({**d, "latency_s": 0.3, "sim": {"latency": "uniform", "dropouts": [[20.0, 30.0]]}})
    res = simulate(scenario(sensors, duration_s=40.0, seed=3))
    reg = default_registry()
    plugins = {s.id: reg.get(s.type)(s, res.rig) for s in res.rig.sensors}
    seen = set()
    for m in res.measurements:
        if m.sensor_id == "imu":
            continue
        seen.add(m.sensor_id)
        assert not 20.0 <= m.t_valid < 30.0, m
        assert 0.0 <= m.t_arrival - m.t_valid <= 0.3 + 1e-12
        assert np.all(np.isfinite(m.value))
        assert plugins[m.sensor_id].check(m) is None, (m.sensor_id, plugins[m.sensor_id].check(m))
        if m.sensor_id == "lidar":  # no scan pair across the dropout
            assert not (m.value[0] < 20.0 and m.t_valid >= 30.0)
    assert seen == {d["id"] for d in sensors}


def test_plugins_put_their_factors_on_the_right_keys():
    rig = parse_rig({"sensors": [
        {"id": "pr", "type": "pseudorange", "rate_hz": 1},
        {"id": "dr", "type": "delta_range", "rate_hz": 1, "params": {"clock": "pr"}},
        {"id": "lidar", "type": "lidar2d", "rate_hz": 1},
        {"id": "planes", "type": "planes", "rate_hz": 1},
        {"id": "rng", "type": "ranging", "rate_hz": 1},
        {"id": "mag", "type": "magnetometer", "rate_hz": 1},
        {"id": "incl", "type": "inclinometer", "rate_hz": 1}]})
    reg = default_registry()
    P = {s.id: reg.get(s.type)(s, rig) for s in rig.sensors}
    ctx = FakeCtx(P, rig)
    M = Measurement.make
    up = np.array([0.0, 0.0, 2e7])
    s1, s2 = ctx.state(1.0), ctx.state(2.0)

    (f,) = P["pr"].factors(M("pr", 1.0, np.r_[2e7, up]), ctx)
    k_clock = ctx.bias[("pr", s1.index)]
    assert list(f.keys()) == [s1.pose, k_clock]
    assert np.allclose(ctx.py[k_clock], [0.0, 0.0])  # warm start: bias = rho - range = 0 here
    (f,) = P["dr"].factors(M("dr", 1.0, np.r_[0.0, up, 0, 0, 0]), ctx)
    assert list(f.keys()) == [s1.pose, s1.vel, k_clock]   # the pseudo-range's clock block
    assert ("dr", s1.index) not in ctx.bias

    (f,) = P["lidar"].factors(M("lidar", 2.0, [1.0, 1.0, 0.0, 0.0]), ctx)
    assert list(f.keys()) == [s1.pose, s2.pose]

    (f1,) = P["planes"].factors(M("planes", 1.0, [7, 1.0, 0, 0, 4.0]), ctx)
    (f2,) = P["planes"].factors(M("planes", 2.0, [7, 1.0, 0, 0, 3.0]), ctx)
    assert f1.keys()[0] == s1.pose and f2.keys()[0] == s2.pose and f1.keys()[1] == f2.keys()[1]

    a = P["rng"].factors(M("rng", 1.0, [10.0, 5.0, 5.0, 0.0]), ctx)
    b = P["rng"].factors(M("rng", 2.0, [11.0, 5.0, 5.0, 0.0]), ctx)
    assert [type(x).__name__ for x in a] == ["PriorFactorPoint3", "RangeFactor3D"]
    assert [type(x).__name__ for x in b] == ["RangeFactor3D"]           # one beacon, one prior
    assert list(b[0].keys()) == [s2.pose, a[0].keys()[0]]

    assert P["mag"].factors(M("mag", 1.0, np.arange(12.0)), ctx) == []   # made at the update
    P["mag"].before_update(ctx, np.inf)
    (f,) = ctx.added[-1:]
    assert isinstance(f, gtsam.GPSFactorArm) and list(f.keys()) == [s1.pose] and f.dim() == 3
    (f,) = P["incl"].factors(M("incl", 2.0, [0.01, -0.02]), ctx)
    assert list(f.keys()) == [s2.pose] and f.dim() == 2


def test_gnss_plugged_in_mid_run_with_robust_loss():
    """Pseudo-range + delta-range (Cauchy) online only from 100 s of a 130 s
    drive: the fresh clock is found and the IMU drift (180 m at 100 s,
    measured) is removed; RMS after 110 s measured 1.6 m (<= 5 m)."""
    rob = {"kind": "cauchy", "threshold": 2.0}
    pr = {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0}, "robust": rob}
    dr = {"id": "dr", "type": "delta_range", "rate_hz": 1, "params": {"clock": "pr"}, "robust": rob}
    sc = scenario([pr, dr], duration_s=130.0, seed=11)
    sc = sc.model_copy(update={"schedule": {"pr": [(100.0, 131.0)], "dr": [(100.0, 131.0)]}})
    _, e = run(simulate(sc), ["imu", "pr", "dr"])
    t, d = e["t"], np.linalg.norm(e["pos"], axis=1)
    assert d[(t > 95) & (t < 100)].min() > 50.0
    assert rms(e["pos"][t > 110]) <= 5.0


@pytest.mark.slow
def test_receiver_clock_steps_are_repaired():
    """A consumer receiver steers its clock in whole milliseconds: every
    pseudo-range of an epoch jumps by the same c * 1 ms (300 km). Two steps
    (+1 ms at 30 s, -2 ms at 60 s) are found and taken out: the RMS is the
    clean run's; without the repair the run is lost."""
    from allsource.sensors.pseudorange import MS_M
    pr = {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0}}
    res = simulate(scenario([pr], duration_s=90.0, seed=11))
    steps = [(30.0, 1), (60.0, -2)]

    def stepped(m):
        if m.sensor_id != "pr":
            return m
        k = sum(n for t, n in steps if m.t_valid >= t)
        return Measurement.make("pr", m.t_valid, np.r_[m.value[0] + k * MS_M, m.value[1:]], m.t_arrival)

    ms = [stepped(m) for m in res.measurements]
    _, clean = run(res, ["imu", "pr"])
    est, rep = run(res, ["imu", "pr"], measurements=ms)
    p = est.plugins["pr"]
    assert [(round(t), k) for t, k in p.clock_jumps] == [(30, 1), (60, -2)]
    assert rms(rep["pos"]) <= 1.02 * rms(clean["pos"]), (rms(rep["pos"]), rms(clean["pos"]))
    off = res.rig.model_copy(update={"sensors": [s.model_copy(update={"noise": {**s.noise, "clock_jump_tolerance_m": None}})
                                                 if s.id == "pr" else s for s in res.rig.sensors]})
    _, raw = run(dataclasses.replace(res, rig=off), ["imu", "pr"], measurements=ms)
    assert rms(raw["pos"]) > 10 * rms(clean["pos"]), rms(raw["pos"])


@pytest.mark.slow
@pytest.mark.parametrize("case", ["partial epoch", "step mid-epoch", "half-millisecond step"])
def test_clock_faults_shift_no_good_range(case):
    """The clock-step repair trusts only a whole epoch. 4 of the 7 ranges of
    the epoch at 30 s 1 ms long (a step was recorded and the good ranges
    shifted: 97.7 km RMS): each repaired alone, no step. A 1 ms step from the
    4th range of that epoch on: those repaired alone, the step recorded at the
    next epoch, whose 7 ranges agree. A 0.5 ms step from 30 s on (47.6 km): the
    7 ranges of that epoch refused and counted, the step recorded after it.
    Measured: 2.523, 2.523 and 2.395 m against 2.523 m clean."""
    from allsource.sensors.pseudorange import MS_M
    pr = {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0}}
    res = simulate(scenario([pr], duration_s=90.0, seed=11))
    epochs: dict[float, list[int]] = {}
    for i, m in enumerate(res.measurements):
        if m.sensor_id == "pr":
            epochs.setdefault(m.t_valid, []).append(i)
    t30 = min(t for t in epochs if t >= 30.0)
    later = [i for t in sorted(epochs) if t > t30 for i in epochs[t]]
    assert len(epochs[t30]) == 7
    shift, idx = {"partial epoch": (MS_M, epochs[t30][:4]),
                  "step mid-epoch": (MS_M, epochs[t30][3:] + later),
                  "half-millisecond step": (0.5 * MS_M, epochs[t30] + later)}[case]
    ms = list(res.measurements)
    for i in idx:
        m = ms[i]
        ms[i] = Measurement.make("pr", m.t_valid, np.r_[m.value[0] + shift, m.value[1:]], m.t_arrival)
    _, clean = run(res, ["imu", "pr"])
    est, e = run(res, ["imu", "pr"], measurements=ms)
    assert rms(e["pos"]) <= 1.5 * rms(clean["pos"]), (rms(e["pos"]), rms(clean["pos"]))
    p = est.plugins["pr"]
    refused = {k: n for k, n in est.rejections.items() if k[0] == "pr"}
    if case == "partial epoch":
        assert p.clock_jumps == [] and not refused
        assert p.clock_faults == {"offset in part of an epoch, not a clock step": 1}
    elif case == "step mid-epoch":
        assert p.clock_jumps == [(t30 + 1.0, 1.0)] and not refused
    else:
        assert [(t, round(k, 3)) for t, k in p.clock_jumps] == [(t30, 0.5)]
        assert refused == {("pr", "pseudo-range off the predicted clock by a fraction of a millisecond"): 7}


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_gps_outliers_with_the_default_innovation_gate(seed):
    """5 % of the fixes moved 50-500 m, no robust loss: the innovation gate alone
    keeps the online RMS within 1.5x the clean run's (measured 0.97, 1.02, 1.00;
    without it 16x). Every refused reading is one of the moved fixes."""
    gps = {"id": "gps", "type": "gps", "rate_hz": 1, "noise": {"sigma_h": 2.0, "sigma_v": 2.0},
           "extrinsic": {"translation": [0.5, 0.0, 1.2]}}
    out = {"truth": {"outlier_rate": 0.05, "outlier_m": [50.0, 500.0]}}
    clean = simulate(scenario([gps], duration_s=90.0, seed=seed))
    bad = simulate(scenario([{**gps, "sim": out}], duration_s=90.0, seed=seed))
    from allsource.evaluation.metrics import Reference
    ref = Reference.from_truth(bad.truth)
    moved = {m.t_valid for m in bad.measurements if m.sensor_id == "gps"
             and np.linalg.norm(m.value - ref.position(np.array([m.t_valid]))[0]) > 30.0}
    assert 3 <= len(moved) <= 8
    est, e = run(bad, ["imu", "gps"])
    r_clean = rms(run(clean, ["imu", "gps"])[1]["pos"])
    assert rms(e["pos"]) <= 1.5 * r_clean, (rms(e["pos"]), r_clean)
    refused = sum(n for (sid, why), n in est.rejections.items() if "innovation gate" in why)
    assert refused <= len(moved) and refused >= len(moved) - 1, (dict(est.rejections), len(moved))


def test_redescending_losses_get_tight_relinearization_on_either_backend():
    """With the full history's 1 m / skip 10, Cauchy on libRSF's heavy-tailed ranges
    gave 28.4 m instead of 0.207 m (docs/sensors.md): a rig with a redescending loss
    or a mixture gets the fixed-lag thresholds on either backend; Huber keeps the defaults."""
    from allsource.rig import RELINEARIZE_DEFAULTS, parse_rig

    def cfg(kind, smoother):
        noise = {"mixture": True} if kind == "mixture" else {"robust": {"kind": kind, "threshold": 2.0}}
        rig = parse_rig({"sensors": [{"id": "g", "type": "gps", "rate_hz": 1, **noise}]})
        return Estimator(rig, smoother=smoother).cfg
    tight = RELINEARIZE_DEFAULTS["fixed_lag"]
    assert tight["relinearize_translation_m"] <= 0.05
    for kind in ("cauchy", "dcs", "mixture"):
        c = cfg(kind, "full")
        assert (c.relinearize_translation_m, c.relinearize_skip) == (tight["relinearize_translation_m"], 1)
    c = cfg("huber", "full")
    assert (c.relinearize_translation_m, c.relinearize_skip) == (1.0, 10)
