"""The gauge-anchored marginal (core/gauge.py): its Jacobian against numerical
differences, its answer to the gauge, and what a refreshed window knows of
its heading."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from allsource.core.gauge import AnchoredMarginal, UP, anchored, directions

X, V, B, L = (lambda i, c=c: gtsam.symbol(c, i) for c in "xvbl")
KINDS = {X(0): "pose", V(0): "velocity", B(0): "invariant", L(0): "point", X(1): "pose"}


def _values(rng, scale=1.0) -> gtsam.Values:
    v = gtsam.Values()
    for i in (0, 1):
        v.insert(X(i), gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * scale),
                                   rng.normal(size=3) * 20 * scale))
    v.insert(V(0), rng.normal(size=3) * 5)
    v.insert(B(0), gtsam.imuBias.ConstantBias(rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.01))
    v.insert(L(0), rng.normal(size=3) * 30)
    return v


def _marginal(rng) -> gtsam.JacobianFactor:
    """A dense linear factor on the five keys (6+3+6+3+6 = 24 columns, 30 rows)."""
    g = gtsam.GaussianFactorGraph()
    dims = {X(0): 6, V(0): 3, B(0): 6, L(0): 3, X(1): 6}
    keys = list(dims)
    for a in range(0, len(keys), 2):   # a whole factor from blocks of up to three keys, stacked
        ks = keys[a:a + 3]
        blocks = [rng.normal(size=(6, dims[k])) for k in ks]
        args = [x for k, A in zip(ks, blocks) for x in (k, A)]
        g.add(gtsam.JacobianFactor(*args, rng.normal(size=6), gtsam.noiseModel.Unit.Create(6)))
    return gtsam.JacobianFactor(g)


def _local_tangent(values: gtsam.Values, keys, xi: np.ndarray) -> gtsam.Values:
    """values with every key moved by its part of xi (retract)."""
    out = gtsam.Values()
    o = 0
    for k in keys:
        ch = chr(gtsam.Symbol(k).chr())
        if ch == "x":
            out.insert(k, values.atPose3(k).retract(xi[o:o + 6]))
            o += 6
        elif ch == "b":
            out.insert(k, values.atConstantBias(k).retract(xi[o:o + 6]))
            o += 6
        else:
            out.insert(k, values.atPoint3(k) + xi[o:o + 3])
            o += 3
    return out


def _numerical(m: AnchoredMarginal, x: gtsam.Values, h=1e-6) -> np.ndarray:
    n = int(m.offsets[-1])
    J = np.zeros((m.A.shape[0], n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        J[:, i] = (m.factor.unwhitenedError(_local_tangent(x, m.keys, e))
                   - m.factor.unwhitenedError(_local_tangent(x, m.keys, -e))) / (2 * h)
    return J


def _jacobian(m: AnchoredMarginal, x: gtsam.Values) -> np.ndarray:
    return m.factor.linearize(x).jacobian()[0]


def test_at_its_point_it_is_the_linear_factor_and_its_jacobian_is_numerical():
    rng = np.random.default_rng(3)
    point = _values(rng)
    jf = _marginal(rng)
    m = AnchoredMarginal(jf, point, KINDS)
    A, b = jf.jacobian()
    np.testing.assert_allclose(m.factor.unwhitenedError(point), -b, atol=1e-12)
    np.testing.assert_allclose(_jacobian(m, point), A, atol=1e-9)
    np.testing.assert_allclose(_numerical(m, point), A, atol=1e-6)


def test_away_from_its_point_it_answers_the_heading_as_there_and_all_else_numerically():
    """At another point (rotations of up to a radian, positions tens of metres
    off): the Jacobian along the rotation about up there is A n(point), and on
    every direction orthogonal to it the numerical derivative."""
    rng = np.random.default_rng(4)
    point = _values(rng)
    m = AnchoredMarginal(_marginal(rng), point, KINDS)
    for trial in range(3):
        x = _local_tangent(point, m.keys, rng.normal(size=int(m.offsets[-1])) * 0.5)
        J, num = _jacobian(m, x), _numerical(m, x)
        n = np.concatenate([directions(KINDS[k], v)[:, 3] for k, v in zip(m.keys, m.values(x))])
        n0 = np.concatenate([directions(KINDS[k], v)[:, 3] for k, v in zip(m.keys, m.point)])
        P = np.eye(len(n)) - np.outer(n, n) / (n @ n)
        np.testing.assert_allclose(J @ P, num @ P, atol=1e-5)
        np.testing.assert_allclose(J @ n, m.A @ n0, atol=1e-8)
        assert np.abs((num - J) @ n).max() > 1e-3   # the error's own derivative along it differs


def test_the_gauge_moves_a_pose_as_a_rotation_about_up_and_a_translation():
    rng = np.random.default_rng(5)
    pose = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 10)
    N = directions("pose", pose)
    g = np.array([3e-4, -2e-4, 5e-4, 1e-5])   # a small translation and yaw (first order)
    Rz = gtsam.Rot3.Rz(g[3])
    moved = gtsam.Pose3(Rz.compose(pose.rotation()), Rz.rotate(pose.translation()) + g[:3])
    np.testing.assert_allclose(pose.localCoordinates(moved), N @ g, atol=1e-8)
    p = rng.normal(size=3) * 10
    np.testing.assert_allclose(directions("point", p) @ g, Rz.rotate(p) + g[:3] - p, atol=1e-8)
    np.testing.assert_allclose(directions("velocity", p)[:, 3], np.cross(UP, p))
    assert not directions("invariant", np.zeros(6)).any()
    with pytest.raises(ValueError):
        directions("plane", p)


def test_an_unknown_kind_leaves_the_marginal_as_it_is():
    rng = np.random.default_rng(6)
    point = _values(rng)
    kinds = dict(KINDS)
    assert anchored(_marginal(rng), point, kinds.get) is not None
    del kinds[L(0)]
    assert anchored(_marginal(rng), point, kinds.get) is None


def _heading_sigmas(seconds: float, gauge: bool):
    """Scenario 1 seed 21, IMU + left camera + 2D lidar (nothing observes the heading)
    under the fixed lag and its refresh: the heading sigma of every solution, degrees,
    and the run's RMS."""
    from allsource.estimator import Estimator
    from allsource.evaluation.metrics import Reference, position_errors
    from allsource.sim.scenario import simulate
    from benchmarks.experiments.scenario1 import build_scenario1

    sim = simulate(build_scenario1(seconds, seed=21))
    keep = {"imu", "cam_left", "lidar2d"}
    rig = sim.rig.model_copy(update={
        "sensors": [s for s in sim.rig.sensors if s.id in keep],
        "estimator": sim.rig.estimator.model_copy(update={"smoother": "fixed_lag", "solution_covariance": "full"})})
    est = Estimator(rig)
    if not gauge:
        est.solver.backend._kind_of = None
    sols = [s for s in est.run([m for m in sim.measurements if m.sensor_id in keep]) if s is not None]
    assert est.solver.backend.refreshes > 10
    up = [s.pose.rotation().unrotate(UP) for s in sols]   # the up axis in the body frame
    sig = np.degrees([np.sqrt(u @ s.covariance[:3, :3] @ u) for u, s in zip(up, sols)])
    e = position_errors(np.array([s.t for s in sols]), np.array([s.pose.translation() for s in sols]),
                        Reference.from_truth(sim.truth))
    return sig, float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


@pytest.mark.slow
def test_a_refreshed_window_knows_no_more_of_its_heading_than_its_first_prior():
    """With no heading sensor, the heading's only information is the first state's
    prior (1 deg): the window may lose it, never gain. Anchored to the gauge, the
    refreshed window keeps at least 0.9 of it; with the marginals' Jacobians read at
    the new point as they are, it fell to 0.22 deg within 60 s and the run left the
    truth (measured on 120 s: 6.67 m against 2.04 m and the full history's 2.16 m)."""
    sig, rms = _heading_sigmas(60.0, gauge=True)
    assert sig.min() >= 0.9 * sig[0], (sig.min(), sig[0])
    plain, rms_plain = _heading_sigmas(60.0, gauge=False)
    assert plain.min() < 0.6 * plain[0], (plain.min(), plain[0])
    print(f"heading sigma: first {sig[0]:.2f}, least {sig.min():.2f} deg anchored, {plain.min():.2f} plain; "
          f"RMS {rms:.2f} / {rms_plain:.2f} m")


def test_the_model_is_freed_with_its_factor():
    """The factor's callback holds the model and nothing holds the factor back: once
    no graph and no backend hold them, both are freed (a cycle through GTSAM, which
    Python's collector cannot see, kept every refreshed marginal)."""
    import gc
    import weakref
    rng = np.random.default_rng(7)
    m = AnchoredMarginal(_marginal(rng), _values(rng), KINDS)
    model = weakref.ref(m.model)
    g = gtsam.NonlinearFactorGraph()
    g.add(m.factor)
    del m
    gc.collect()
    assert model() is not None   # the graph's factor still needs it
    del g
    gc.collect()
    assert model() is None
