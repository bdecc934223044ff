"""The motion model declares the variables its states carry beyond pose and
velocity: the state graph makes exactly those keys, with their values, priors
and relinearization thresholds, and constant velocity carries them over a
hole with the factor each declares."""

import inspect
import re

import gtsam
import numpy as np
import pytest

import allsource.registry as registry
from allsource.api import NoiseParams, SensorInfo, SensorPlugin, StateKeys, StateVariable
from allsource.estimator import Estimator
from allsource.core.factor_book import FactorBook
from allsource.core.state_graph import AUX_CHARS, StateGraph, relinearize_thresholds
from allsource.measurement import Measurement
from allsource.motion import constant_velocity
from allsource.motion.constant_velocity import ConstantVelocityModel
from allsource.rig import EstimatorConfig, Planar, parse_rig
from allsource.sensors.imu import ImuMotionModel, ImuNoiseParams

SCALE_THRESHOLD = 0.375   # exact in binary, so it prints as it is


def scale_variable(rw: float = 0.01) -> StateVariable:
    """A toy 1-D variable on every state (a drifting scale, key character c)."""
    return StateVariable(
        "c", 1, lambda cfg: np.array([SCALE_THRESHOLD]), "Double", 1.0,
        lambda key, initial: gtsam.PriorFactorDouble(key, 1.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.5)),
        lambda ka, kb, dt: gtsam.BetweenFactorDouble(ka, kb, 0.0, gtsam.noiseModel.Isotropic.Sigma(
            1, rw * np.sqrt(max(dt, 1e-6)))))


class ToyMotion(SensorPlugin):
    """A motion source whose model is constant velocity with the toy variable."""
    type_name = "toy_motion"
    info = SensorInfo("motion", "differential", ("acceleration",), 3)
    noise_mixture = False

    def motion_model(self):
        return ConstantVelocityModel(2.0, 0.1, (scale_variable(),))

    def ingest(self, m) -> None:
        return None


class ToyScaleNoise(NoiseParams):
    sigma: float = 0.05


class ToyScale(SensorPlugin):
    """Reads the toy variable directly, through the state's declared keys."""
    type_name = "toy_scale"
    info = SensorInfo("unary", "global", ("scale",), 1)
    Noise = ToyScaleNoise
    value_size = 1

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        return [gtsam.PriorFactorDouble(s.motion[0], float(m.value[0]),
                                        self.noise_model([self.noise.sigma], m))]


@pytest.fixture
def toy_registry(monkeypatch):
    reg = registry.SensorRegistry()   # the built-in types (gps) and the toys
    reg.register(ToyMotion)
    reg.register(ToyScale)
    monkeypatch.setattr(registry, "_DEFAULT", reg)
    return reg


def _thresholds(est) -> dict[str, list[float]]:
    """The relinearization thresholds the backend was made with, per key character."""
    text = str(est.backend.params)
    return {c: [float(x) for x in v.split()] for c, v in re.findall(r"'(\w)' -> \[([^\]]*)\]", text)}


def _key_chars(values: gtsam.Values) -> set[str]:
    return {chr(gtsam.Symbol(k).chr()) for k in values.keys()}


def test_a_declared_variable_runs_through_the_estimator(toy_registry):
    rig = parse_rig({"sensors": [{"id": "motion", "type": "toy_motion", "rate_hz": 10},
                                 {"id": "scale", "type": "toy_scale", "rate_hz": 1},
                                 {"id": "gps", "type": "gps", "rate_hz": 1}]})
    est = Estimator(rig, registry=toy_registry)
    for k in range(1, 51):
        t = k / 10
        est.process(Measurement.make("motion", t, [0.0, 0.0, 0.0]))
        if k % 10 == 0:
            est.process(Measurement.make("scale", t, [2.0]))
            est.process(Measurement.make("gps", t, [0.0, 0.0, 0.0]))
    est.finish()
    assert not est.rejections and est.solutions
    values = est.backend.estimate()
    assert _key_chars(values) == {"x", "v", "c"}     # nothing the model did not declare
    scale = [values.atDouble(s.motion[0]) for s in est.timeline]
    assert len(scale) == len(est.timeline) >= 5
    # the prior says 1.0 (sigma 0.5), each reading 2.0 (sigma 0.05): measured 1.998 and above
    assert min(scale) > 1.99 and max(scale) < 2.01
    thresholds = _thresholds(est)
    assert thresholds["c"] == [SCALE_THRESHOLD] and "b" not in thresholds
    pose, vel, own = est.solver.read_state(est.timeline.last)
    assert own == (pytest.approx(scale[-1], abs=1e-12),)


def test_a_rig_without_imu_makes_no_bias_keys():
    rig = parse_rig({"sensors": [{"id": "gps", "type": "gps", "rate_hz": 1},
                                 {"id": "odo", "type": "odometer", "rate_hz": 10}]})
    est = Estimator(rig)
    for k in range(1, 31):
        t = k / 10
        est.process(Measurement.make("odo", t, [1.0]))
        if k % 10 == 0:
            est.process(Measurement.make("gps", t, [t, 0.0, 0.0]))
    est.finish()
    assert not est.rejections
    assert all(s.motion == () for s in est.timeline)
    assert _key_chars(est.backend.estimate()) == {"x", "v"}
    assert set(_thresholds(est)) == {"x", "v", *AUX_CHARS.values()}


def test_the_imu_declares_its_bias_with_the_thresholds_of_before():
    rig = parse_rig({"sensors": [{"id": "imu", "type": "imu", "rate_hz": 100}]})
    est = Estimator(rig)
    (bias,) = est.motion.variables
    other = est.cfg.relinearize_other
    assert (bias.symbol, bias.dim, bias.value_type) == ("b", 6, "ConstantBias")
    before = np.r_[np.full(3, 0.1 * other), np.full(3, 0.01 * other)]
    np.testing.assert_array_equal(bias.threshold(est.cfg), before)
    np.testing.assert_allclose(_thresholds(est)["b"], before, rtol=1e-5)   # as printed by GTSAM
    first = est.timeline.first
    assert first.motion == (gtsam.symbol("b", first.index),)


def _hole_model() -> ImuMotionModel:
    m = ImuMotionModel(ImuNoiseParams(), None, 2.0, 0.1)
    for t in np.r_[np.arange(0.0, 1.0, 0.01), np.arange(2.0, 3.0, 0.01)]:
        m.add_sample(float(t), [0.0, 0.0, 9.81], [0.0, 0.0, 0.0])
    return m


def test_constant_velocity_bridging_an_imu_hole_carries_the_bias_the_imu_declares():
    m = _hole_model()
    B = lambda i: gtsam.symbol("b", i)  # noqa: E731
    a = StateKeys(0, 0.5, gtsam.symbol("x", 0), gtsam.symbol("v", 0), (B(0),))
    b = StateKeys(1, 2.5, gtsam.symbol("x", 1), gtsam.symbol("v", 1), (B(1),))
    seg = m.segment(a, b, horizon=10.0, live=False)
    assert not isinstance(seg.factors[0], gtsam.CombinedImuFactor)   # the hole: constant velocity
    assert len(seg.factors) == 2
    carried = m.variables[0].between(B(0), B(1), 2.0)
    assert seg.factors[1].equals(carried, 1e-12)    # the IMU's own random walk, 2 s of it
    # the bridge names no IMU type: without carried variables it emits its own factor only
    bare = ConstantVelocityModel(2.0, 0.1).segment(a, b, 10.0, False)
    assert len(bare.factors) == 1 and list(bare.factors[0].keys()) == [a.pose, a.vel, b.pose, b.vel]
    source = inspect.getsource(constant_velocity)
    assert "ConstantBias" not in source and "imuBias" not in source


def test_constant_velocity_carries_any_declared_variable():
    var = scale_variable(rw=0.2)
    C = lambda i: gtsam.symbol("c", i)  # noqa: E731
    a = StateKeys(0, 1.0, gtsam.symbol("x", 0), gtsam.symbol("v", 0), (C(0),))
    b = StateKeys(1, 1.5, gtsam.symbol("x", 1), gtsam.symbol("v", 1), (C(1),))
    seg = ConstantVelocityModel(2.0, 0.1, (var,)).segment(a, b, 10.0, False)
    assert len(seg.factors) == 2 and seg.factors[1].equals(var.between(C(0), C(1), 0.5), 1e-12)
    # sigma 0.2 * sqrt(0.5 s): a step of 0.1 costs (0.1 / 0.1414)^2 / 2 = 0.25
    v = gtsam.Values()
    v.insert(C(0), 1.0)
    v.insert(C(1), 1.1)
    assert seg.factors[1].error(v) == pytest.approx(0.25, rel=1e-9)


@pytest.mark.parametrize("symbol", ["x", "v", "h", "bb"])
def test_a_declared_key_character_must_be_free(symbol):
    var = scale_variable()
    model = ConstantVelocityModel(2.0, 0.1, (StateVariable(symbol, 1, var.threshold, "Double", 1.0, var.prior, var.between),))
    with pytest.raises(ValueError, match="key character"):
        StateGraph(EstimatorConfig().resolved("fixed_lag"), model, FactorBook())


def test_a_declared_threshold_has_the_variable_s_dimension():
    var = scale_variable()
    bad = StateVariable("c", 2, var.threshold, "Double", 1.0, var.prior, var.between)
    with pytest.raises(ValueError, match=r"threshold of shape \(1,\) for dimension 2"):
        relinearize_thresholds(EstimatorConfig().resolved("fixed_lag"), (bad,))


def test_the_rig_plane_is_a_state_constraint():
    assert EstimatorConfig().state_constraints() == []
    (plane,) = EstimatorConfig(planar=Planar(z_m=1.5)).state_constraints()
    s = StateKeys(3, 0.0, gtsam.symbol("x", 3), gtsam.symbol("v", 3))
    f = plane(s)
    assert list(f.keys()) == [s.pose]
    v = gtsam.Values()
    v.insert(s.pose, gtsam.Pose3(gtsam.Rot3(), np.array([4.0, 5.0, 1.7])))
    # 0.2 m off the plane, sigma 0.01 m: 0.5 * 20^2
    assert f.error(v) == pytest.approx(200.0, rel=1e-9)


def _imu_keys(i: int, t: float) -> StateKeys:
    return StateKeys(i, t, gtsam.symbol("x", i), gtsam.symbol("v", i), (gtsam.symbol("b", i),))


@pytest.mark.parametrize("late_sample", [False, True])
def test_a_segment_reuses_the_gate_s_propagation_only_over_the_same_samples(late_sample):
    """The innovation gate's propagation over a span is that segment's
    preintegration when no sample came into it since; with one more sample
    inside, the segment is integrated again."""
    rng = np.random.default_rng(3)
    samples = [(float(t), rng.normal([0.1, -0.2, 9.81], 0.3).tolist(), rng.normal(0, 0.05, 3).tolist())
               for t in np.arange(0.0, 1.0, 0.01)]

    def model(upto):
        m = ImuMotionModel(ImuNoiseParams(), None, 2.0, 0.1)
        for t, acc, gyr in samples:
            if t < upto:
                m.add_sample(t, acc, gyr)
        return m
    a, b = _imu_keys(0, 0.0), _imu_keys(1, 0.5)
    reused = model(0.455 if late_sample else 0.5)   # the samples before b.t, all or but the last five
    reused.propagate(gtsam.Pose3(), np.zeros(3), (gtsam.imuBias.ConstantBias(),), a.t, b.t)
    propagated = reused._propagated[(a.t, b.t)][0]
    for t, acc, gyr in samples:
        if t > reused.samples.last_time:
            reused.add_sample(t, acc, gyr)
    fresh = model(1.0)
    seg, ref = reused.segment(a, b, 10.0, True), fresh.segment(a, b, 10.0, True)
    # a reused preintegration, or a fresh one: the same, bit for bit
    assert np.array_equal(seg.pim.preintMeasCov(), ref.pim.preintMeasCov())
    assert np.array_equal(seg.pim.deltaPij(), ref.pim.deltaPij())
    assert (seg.pim is propagated) == (not late_sample)
    assert seg.pim.deltaTij() == pytest.approx(0.5, abs=1e-12)
    assert not reused._propagated   # taken, or found stale and dropped


def test_the_imu_propagation_s_jacobian_and_noise_are_those_of_its_preintegration():
    """propagate's F is the Jacobian of the predicted [rotation, position, velocity]
    (rotation on the right, position and velocity in the navigation frame) with
    respect to the same at the start, numerically to 1e-6 over 0.5 s of samples
    with zero bias; its Q is the preintegration's covariance with position and
    velocity turned into the navigation frame, G C G' with G = diag(I, R, R)."""
    rng = np.random.default_rng(5)
    m = ImuMotionModel(ImuNoiseParams(), None, 2.0, 0.1)
    for t in np.arange(0.0, 0.6, 0.01):
        m.add_sample(float(t), rng.normal([0.3, -0.2, 9.81], 0.5), rng.normal(0, 0.2, 3))
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.7, -0.2, 0.1), np.array([10.0, -4.0, 2.0]))
    vel, own = np.array([3.0, 1.0, -0.5]), (gtsam.imuBias.ConstantBias(),)
    p, v, F, Q = m.propagate(pose, vel, own, 0.0, 0.5)

    def state(pose_, vel_):
        q, w, *_ = m.propagate(pose_, vel_, own, 0.0, 0.5)
        return q, w
    h = 1e-6
    num = np.zeros((9, 9))
    for i in range(9):
        d = np.zeros(9)
        d[i] = h
        R = pose.rotation().compose(gtsam.Rot3.Expmap(d[:3]))
        q, w = state(gtsam.Pose3(R, pose.translation() + d[3:6]), vel + d[6:])
        num[:, i] = np.r_[gtsam.Rot3.Logmap(p.rotation().between(q.rotation())),
                          q.translation() - p.translation(), w - v] / h
    np.testing.assert_allclose(F, num, atol=1e-6 * np.abs(F).max())
    G = np.eye(9)
    G[3:6, 3:6] = G[6:9, 6:9] = pose.rotation().matrix()
    C = m._propagated[(0.0, 0.5)][0].preintMeasCov()[:9, :9]
    np.testing.assert_allclose(Q, G @ C @ G.T, rtol=1e-12, atol=1e-15 * np.abs(Q).max())


def test_the_sample_buffer_reads_every_sample_in_order_across_growth_and_drops():
    """ImuSamples keeps new samples in a list until the arrays are read: reads
    between additions, a growth past the first 1024 and drops of the oldest give
    exactly the samples added, in order."""
    from allsource.sensors.imu import ImuSamples
    rng = np.random.default_rng(3)
    buf, ts, vs, first = ImuSamples(), [], [], 0
    for i in range(3000):
        t, v = 0.01 * i, rng.normal(size=6)
        if i % 3:
            buf.append(t, v.tolist())
        else:
            buf.add(t, v[:3], v[3:])
        ts.append(t)
        vs.append(v)
        if i % 250 == 249:
            buf.drop_before(0.01 * (i - 100))
            first = i - 100
        if i % 37 == 0 or i % 250 == 249:
            assert len(buf) == len(ts) - first
            assert np.array_equal(buf.t, ts[first:]) and np.array_equal(buf.v, np.array(vs[first:]))
    assert buf.last_time == ts[-1]
    with pytest.raises(ValueError, match="not after the previous one"):
        buf.add(ts[-1], np.zeros(3), np.zeros(3))
