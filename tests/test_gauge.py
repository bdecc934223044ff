"""The gauge-anchored marginal (core/gauge.py): its Hessian against one made
from numerical differences of its error, its answer to the gauge, and what a
refreshed window knows of its heading."""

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


def _local(a: gtsam.Values, b: gtsam.Values, keys) -> np.ndarray:
    """b - a in a's tangent, key by key (the inverse of `_local_tangent`)."""
    d = []
    for k in keys:
        ch = chr(gtsam.Symbol(k).chr())
        if ch == "x":
            d.append(a.atPose3(k).localCoordinates(b.atPose3(k)))
        elif ch == "b":
            d.append(a.atConstantBias(k).localCoordinates(b.atConstantBias(k)))
        else:
            d.append(b.atPoint3(k) - a.atPoint3(k))
    return np.concatenate(d)


def _error(jf: gtsam.JacobianFactor, point: gtsam.Values, x: gtsam.Values) -> np.ndarray:
    """The marginal's whitened error at x: A local(point, x) - b (what it is, from the test's side)."""
    A, b = jf.jacobian()
    return A @ _local(point, x, [int(k) for k in jf.keys()]) - b


def _numerical(jf, point, x, h=1e-6) -> np.ndarray:
    keys = [int(k) for k in jf.keys()]
    n = jf.jacobian()[0].shape[1]
    J = np.zeros((jf.jacobian()[0].shape[0], n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        J[:, i] = (_error(jf, point, _local_tangent(x, keys, e))
                   - _error(jf, point, _local_tangent(x, keys, -e))) / (2 * h)
    return J


def _rotation(keys, vals) -> np.ndarray:
    return np.concatenate([directions(KINDS[k], v)[:, 3] for k, v in zip(keys, vals)])


def _hessian(f: gtsam.LinearContainerFactor, x: gtsam.Values, keys) -> tuple:
    """G, g, f of the factor linearized at x, its columns in the order of keys."""
    lf = gtsam.HessianFactor(f.linearize(x))
    assert [int(k) for k in lf.keys()] == keys
    aug = lf.augmentedInformation()
    return aug[:-1, :-1], aug[:-1, -1], aug[-1, -1]


def test_at_its_point_it_is_the_marginal():
    rng = np.random.default_rng(3)
    point = _values(rng)
    jf = _marginal(rng)
    m = AnchoredMarginal(jf, point, KINDS)
    A, b = jf.jacobian()
    G, g, f = _hessian(m.at(point), point, m.keys)
    np.testing.assert_allclose(G, A.T @ A, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(g, A.T @ b, rtol=1e-10, atol=1e-9)
    assert f == pytest.approx(b @ b, rel=1e-10)


def test_away_from_its_point_it_answers_the_heading_as_there_and_all_else_numerically():
    """At another point (rotations of up to a radian, positions tens of metres off),
    the anchored Jacobian J is, along the rotation about up n there, A n(point), and on
    every direction orthogonal to n the error's numerical derivative. The factor read
    there is the Hessian of that linearization: G = J'J, g = -J'e, f = e'e; so its
    information along n is what the marginal had along n(point), not what A gives n."""
    rng = np.random.default_rng(4)
    point = _values(rng)
    jf = _marginal(rng)
    A = jf.jacobian()[0]
    m = AnchoredMarginal(jf, point, KINDS)
    n0 = _rotation(m.keys, m.point)
    for trial in range(3):
        x = _local_tangent(point, m.keys, rng.normal(size=int(m.offsets[-1])) * 0.5)
        n = _rotation(m.keys, m.values(x))
        w = n / (n @ n)
        num = _numerical(jf, point, x)
        J = num - np.outer(num @ n, w) + np.outer(A @ n0, w)
        e = _error(jf, point, x)
        G, g, f = _hessian(m.at(x), x, m.keys)
        np.testing.assert_allclose(G, J.T @ J, rtol=0, atol=1e-7 * np.abs(J.T @ J).max())
        np.testing.assert_allclose(g, -J.T @ e, rtol=0, atol=1e-7 * np.abs(J.T @ e).max())
        assert f == pytest.approx(e @ e, rel=1e-9)
        assert n @ G @ n == pytest.approx((A @ n0) @ (A @ n0), rel=1e-9)
        assert abs((A @ n) @ (A @ n) - (A @ n0) @ (A @ n0)) > 0.05 * (A @ n0) @ (A @ n0)   # read as it is


def test_it_moves_its_linear_term_as_any_linear_factor_away_from_where_it_was_read():
    """Held at x, it is a LinearContainerFactor: at y it keeps its Hessian and shifts
    its linear term (what iSAM2 reads before the factor leaves with its state)."""
    rng = np.random.default_rng(8)
    point = _values(rng)
    m = AnchoredMarginal(_marginal(rng), point, KINDS)
    x = _local_tangent(point, m.keys, rng.normal(size=int(m.offsets[-1])) * 0.3)
    y = _local_tangent(x, m.keys, rng.normal(size=int(m.offsets[-1])) * 1e-3)
    f = m.at(x)
    Gx, gx, _ = _hessian(f, x, m.keys)
    Gy, gy, _ = _hessian(f, y, m.keys)
    d = _local(x, y, m.keys)
    np.testing.assert_array_equal(Gy, Gx)
    np.testing.assert_allclose(gy, gx - Gx @ d, rtol=1e-9, atol=1e-9 * np.abs(gx).max())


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
