"""Wheel odometry composed between the states of the grid (attach: composed):
the composition and its covariance, the factor against a chain of per-reading
factors, arrival order, rejections, and the ground robot's accuracy."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from allsource.estimator import Estimator
from allsource.factors.planar_increment import between_factor, compose
from allsource.measurement import Measurement
from allsource.rig import parse_rig
from allsource.runner import run
from allsource.sim.delivery import with_latency
from allsource.sim.scenario import load_scenario, simulate

SIG = np.array([0.05, 0.05, 0.01])


def _twists(n: int, seed: int = 3) -> np.ndarray:
    """A robot at about 1 m/s turning up to 0.5 rad/s, 20 readings a second."""
    rng = np.random.default_rng(seed)
    return np.c_[1.0 + 0.2 * rng.standard_normal(n), 0.05 * rng.standard_normal(n),
                 0.5 * np.sin(np.linspace(0, 3, n))]


def _arrays(u: np.ndarray, dt: float = 0.05):
    n = len(u)
    return u, np.tile(SIG, (n, 1)), np.full(n, dt), np.full(n, dt)


@pytest.mark.parametrize("integration", ["exp", "earlier_frame"])
def test_composition_is_gtsams_pose2_step_by_step(integration):
    """The vectorized composition against GTSAM's Pose2, one step at a time (compose
    the increments, carry the covariance with Ad(d^-1) and add each step's noise through
    ExpmapDerivative): the same to 1e-12 m / 1e-15 of covariance."""
    u = _twists(50)
    T, P = compose(*_arrays(u), integration)
    Tr, Pr = gtsam.Pose2(), np.zeros((3, 3))
    for x in u:
        if integration == "exp":
            d, J = gtsam.Pose2.Expmap(x * 0.05), gtsam.Pose2.ExpmapDerivative(x * 0.05)
        else:
            d = gtsam.Pose2(*(x * 0.05))
            c, s_ = math.cos(x[2] * 0.05), math.sin(x[2] * 0.05)
            J = np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])
        A = d.inverse().AdjointMap()
        JS = J * (SIG * 0.05)
        Pr = A @ Pr @ A.T + JS @ JS.T
        Tr = Tr.compose(d)
    assert gtsam.Pose2.Logmap(Tr.between(T)) == pytest.approx(np.zeros(3), abs=1e-12)
    np.testing.assert_allclose(P, Pr, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("integration", ["exp", "earlier_frame"])
def test_composed_covariance_against_monte_carlo(integration):
    """The propagated covariance of 20 readings (1 s) against 4000 compositions of
    noisy twists (fixed seed): each standard deviation within 5 % (the Monte Carlo's
    own spread is about 1.1 %), the correlations within 0.05."""
    u = _twists(20)
    T, P = compose(*_arrays(u), integration)
    rng = np.random.default_rng(7)
    xs = []
    for _ in range(4000):
        noisy = u + SIG * rng.standard_normal(u.shape)
        xs.append(gtsam.Pose2.Logmap(T.between(compose(*_arrays(noisy), integration)[0])))
    C = np.cov(np.array(xs).T)
    sd, sd_mc = np.sqrt(np.diag(P)), np.sqrt(np.diag(C))
    np.testing.assert_allclose(sd, sd_mc, rtol=0.05)
    np.testing.assert_allclose(P / np.outer(sd, sd), C / np.outer(sd_mc, sd_mc), atol=0.05)


def test_composed_factor_gives_the_chain_estimate():
    """Odometry and two position fixes, solved in GTSAM: one composed factor gives the
    estimate and covariance of the end pose that a chain of 40 per-reading
    BetweenFactorPose2 (the readings' noise each, in its increment's frame) gives, to
    1e-4 m / 1e-5 rad and 2 % of each sigma (the chain's marginalized middle poses are
    the only difference: it is linearized at each of them)."""
    u = _twists(40)
    dt = 0.05
    T, P = compose(*_arrays(u, dt))
    fix = gtsam.noiseModel.Isotropic.Sigma(3, 0.3)
    start = gtsam.Pose2(1.0, 2.0, 0.3)
    end_fix = start.compose(T).compose(gtsam.Pose2(0.4, -0.3, 0.05))   # disagrees with the odometry

    def solve(chain: bool):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        g.add(gtsam.PriorFactorPose2(0, start, fix))
        v.insert(0, start)
        if chain:
            pose = start
            for i, x in enumerate(u, 1):
                d = gtsam.Pose2.Expmap(x * dt)
                J = gtsam.Pose2.ExpmapDerivative(x * dt) * (SIG * dt)
                g.add(gtsam.BetweenFactorPose2(i - 1, i, d, gtsam.noiseModel.Gaussian.Covariance(J @ J.T)))
                pose = pose.compose(d)
                v.insert(i, pose)
            last = len(u)
        else:
            g.add(gtsam.BetweenFactorPose2(0, 1, T, gtsam.noiseModel.Gaussian.Covariance(P)))
            v.insert(1, start.compose(T))
            last = 1
        g.add(gtsam.PriorFactorPose2(last, end_fix, fix))
        r = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
        return r.atPose2(last), gtsam.Marginals(g, r).marginalCovariance(last)

    (pc, Cc), (p1, C1) = solve(True), solve(False)
    assert math.hypot(pc.x() - p1.x(), pc.y() - p1.y()) < 1e-4
    assert abs(pc.theta() - p1.theta()) < 1e-5
    np.testing.assert_allclose(np.sqrt(np.diag(C1)), np.sqrt(np.diag(Cc)), rtol=0.02)


def test_split_reading_keeps_its_variance():
    """A reading split between two segments gives each piece its share of the
    variance: the two pieces' variances add up to the whole reading's."""
    x, S = np.array([[1.0, 0.0, 0.0]]), SIG[None, :]
    _, whole = compose(x, S, np.array([0.1]), np.array([0.1]))
    _, first = compose(x, S, np.array([0.03]), np.array([0.1]))
    _, second = compose(x, S, np.array([0.07]), np.array([0.1]))
    for i in (0, 2):   # along the track and the heading (the lateral one also takes the heading's lever)
        assert first[i, i] + second[i, i] == pytest.approx(whole[i, i], rel=1e-12)


def test_between_factor_places_the_planar_covariance():
    T, P = compose(*_arrays(_twists(10)))
    f = between_factor(1, 2, T, P, 1e-4, 0.01)
    m = f.measured()
    assert (m.x(), m.y(), m.rotation().yaw()) == pytest.approx((T.x(), T.y(), T.theta()), abs=1e-12)
    C = f.noiseModel().covariance()
    np.testing.assert_allclose(C[np.ix_([3, 4, 2], [3, 4, 2])], P, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(np.sqrt(np.diag(C)[[0, 1, 5]]), [1e-4, 1e-4, 0.01], rtol=1e-9)


# ---------------------------------------------------------------------- in the estimator
def _ground(seconds: float, sensors: list[str]):
    sc = load_scenario("ground_robot")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": seconds})})
    return simulate(sc, sensors)


def _batch_positions(res):
    return {round(t, 6): pose.translation() for t, pose, _ in res.estimator.trajectory(batch=True)}


@pytest.mark.parametrize("sensors", [["gps", "wheel10"],
                                     pytest.param(["imu", "gps", "wheel100"], marks=pytest.mark.slow)])
def test_in_order_and_delayed_agree_with_composed_odometry(sensors):
    """Readings up to 2 s late (fixed lag): a composed segment is built from the
    readings valid before the data horizon only, so a late reading lands in the same
    factors as in order; the trajectories agree to 1e-6 m."""
    sim = _ground(60, sensors)
    delayed = with_latency(sim.rig, sim.measurements, 2.0, seed=4, delayed=True)
    r_in = run(*with_latency(sim.rig, sim.measurements, 2.0, seed=4, delayed=False))
    r_d = run(*delayed)
    assert r_in.estimator.smoother == "fixed_lag" and not r_in.rejections and not r_d.rejections
    a, b = _batch_positions(r_in), _batch_positions(r_d)
    assert a.keys() == b.keys() and len(a) > 60
    assert max(np.linalg.norm(a[t] - b[t]) for t in a) < 1e-6
    wheel = [m.t_valid for m in delayed[1] if m.sensor_id == sensors[-1]]
    assert sum(1 for x, y in zip(wheel, wheel[1:]) if y < x) > 100   # really out of order


def _estimator(attach: str | None, robust=None) -> Estimator:
    odo = {"id": "odo", "type": "planar_odometer", "rate_hz": 20, "robust": robust}
    if attach:
        odo["attach"] = attach
    rig = parse_rig({"estimator": {"output_rate_hz": 1.0, "state_interval_s": 1.0},
                     "sensors": [odo, {"id": "gps", "type": "gps", "rate_hz": 1}]})
    return Estimator(rig)


def _stream(seconds: float, bad_at: float | None = None) -> list[Measurement]:
    ms = []
    for i in range(1, int(seconds * 20) + 1):
        t = i / 20
        cov = np.diag([1e-12, 1e-12, 1e-12]) if bad_at is not None and abs(t - bad_at) < 1e-9 else None
        ms.append(Measurement.make("odo", t, [1.0, 0.0, 0.0], covariance=cov))
        if i % 20 == 0:
            ms.append(Measurement.make("gps", t, [t, 0.0, 0.0]))
    return ms


def test_composed_makes_no_state_per_reading_and_own_state_does():
    """10 s at 20 Hz: own_state makes a state per reading; composed only the grid's
    (the GPS fixes' and one at each update's horizon), with one odometry factor per
    segment once its readings are in."""
    own, comp = _estimator("own_state"), _estimator(None)
    own.run(_stream(10))
    comp.run(_stream(10))
    assert own.n_states > 200
    assert comp.n_states <= 12
    assert comp.plugins["odo"].attach_mode == "composed" and own.plugins["odo"].attach_mode == "own_state"
    # every segment but the first (no reading before its start) has its factor
    assert comp.book.total(sensor="odo") == comp.n_states - 2


def test_a_bad_reading_is_counted_alone():
    """A reading whose covariance is far below the sensor's noise is refused and
    counted on its own; the segment it fell in is composed of the others."""
    est = _estimator(None)
    est.run(_stream(10, bad_at=3.5))
    assert dict(est.rejections) == {("odo", "covariance far below the sensor's noise (a variance given as a "
                                            "sigma? wrong units?)"): 1}
    clean = _estimator(None)
    clean.run(_stream(10))
    # the next reading's twist (the same here) covers the refused one's interval (measured 2e-6 m
    # apart); 0.2 m short of 10 m: the first second, before any reading, is the motion model's
    p, q = est.solutions[-1].pose.translation(), clean.solutions[-1].pose.translation()
    assert np.linalg.norm(p - q) < 1e-4 and p[0] == pytest.approx(10.0, abs=0.3)


def test_robust_loss_wraps_the_composition_and_mixture_is_refused():
    est = _estimator(None, robust={"kind": "huber", "threshold": 1.345})
    est.run(_stream(5))
    odo = est.book.of_sensor("odo")
    assert odo and all(isinstance(h.factor.noiseModel(), gtsam.noiseModel.Robust) for h in odo)
    with pytest.raises(ValueError, match="composed takes no `mixture`"):
        Estimator(parse_rig({"sensors": [{"id": "odo", "type": "planar_odometer", "rate_hz": 20,
                                          "mixture": True}]}))


@pytest.mark.slow
def test_ground_robot_with_imu_gps_and_wheel_odometry():
    """The ground_robot scenario (300 s, 0.5 km), IMU + GPS (2 m) + 10 Hz wheel
    odometry: online RMS 0.54 m (measured, both composed and a state per reading),
    bound 0.65 m; the window holds a dozen states, not a hundred."""
    sim = _ground(300, ["imu", "gps", "wheel10"])
    res = run(sim.rig, sim.measurements)
    assert not res.rejections
    assert res.estimator.n_states < 2.2 * 300
    from allsource.evaluation.metrics import Reference
    ref = Reference.from_truth(sim.truth)
    t = np.array([s.t for s in res.solutions])
    e = np.array([s.pose.translation() for s in res.solutions]) - ref.position(t)
    rms = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
    assert rms < 0.65, rms
