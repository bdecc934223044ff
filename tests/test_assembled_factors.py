"""Every CustomFactor the project builds, linearized as assembled.

The other Jacobian tests differentiate the error functions; this one takes
the factor object a builder returns (its keys, its callback, its noise
model) and checks what GTSAM's optimizer sees: `factor.linearize(values)`
gives the whitened blocks A (one per key, in the factor's key order) and
b = -(whitened error). They must equal R H and -R e, with H the central
difference of `factor.unwhitenedError` over each key's tangent space
(`Values.retract`, GTSAM's own perturbation for every variable type) and
R the square root of the information matrix the test computes itself from
the sigmas or covariance it passed in (Cholesky: R^T R = Sigma^-1, upper
triangular like GTSAM's); a robust loss scales both by sqrt(w) at the
whitened residual's norm (GTSAM's iteratively reweighted linearization).
"""

from __future__ import annotations

import ast
from pathlib import Path

import gtsam
import numpy as np
import pytest

import allsource
from allsource.factors.fixed_projection import fixed_projection_factor, fixed_stereo_factor
from allsource.factors.gnss import (clock_between_factor, mixture_pseudorange_factor,
                                    pseudorange_factor, range_rate_factor)
from allsource.factors.heading import yaw_factor
from allsource.factors.mixture_range import mixture_range_factor
from allsource.factors.motion import constant_velocity_factor
from allsource.factors.planar import plane_factor, planar_between_factor
from allsource.factors.speed import speed_factor
from allsource.factors.tdoa import tdoa_factor
from allsource.factors.whitened import with_mixture, with_robust
from allsource.noise.scalar_mixture import ScalarMixture

nm = gtsam.noiseModel
RNG = np.random.default_rng(26)
X1, X2, V1, V2, C1, C2, L1, B1 = (gtsam.symbol(c, i) for c, i in
                                  (("x", 1), ("x", 2), ("v", 1), ("v", 2), ("c", 1), ("c", 2), ("l", 1), ("b", 1)))
# A tilted extrinsic (sensor not aligned with the body) and a lever arm
T_BS = gtsam.Pose3(gtsam.Rot3.Ypr(0.4, -0.1, 0.05), np.array([0.6, -0.2, 1.1]))
ARM = np.array([0.5, 0.1, 1.2])


def _pose(spread=20.0):
    return gtsam.Pose3(gtsam.Rot3.Expmap(RNG.normal(0, 0.4, 3)), RNG.normal(0, spread, 3))


def _values(**kv):
    v = gtsam.Values()
    for key, x in kv.items():
        v.insert(globals()[key], x)
    return v


def _diag(sigmas):
    s = np.asarray(sigmas, float)
    return nm.Diagonal.Sigmas(s), np.diag(1.0 / s ** 2)


def _cov(cov):
    cov = np.asarray(cov, float)
    return nm.Gaussian.Covariance(cov), np.linalg.inv(cov)


def _sqrt_info(info):
    return np.linalg.cholesky(info).T


def _numerical_blocks(factor, values, eps):
    """Central differences of the unwhitened error over each key's tangent space, in key order."""
    zero = values.zeroVectors()
    dims = {k: zero.at(k).size for k in values.keys()}

    def moved(key, step):
        delta = gtsam.VectorValues()
        for k, d in dims.items():
            delta.insert(k, step if k == key else np.zeros(d))
        return values.retract(delta)

    blocks = []
    for k in factor.keys():
        cols = []
        for j in range(dims[k]):
            e = []
            for sign in (1.0, -1.0):
                step = np.zeros(dims[k])
                step[j] = sign * eps
                e.append(np.asarray(factor.unwhitenedError(moved(k, step)), float))
            cols.append((e[0] - e[1]) / (2 * eps))
        blocks.append(np.column_stack(cols))
    return blocks


def _check(factor, values, keys, info, weight=lambda r: 1.0, eps=1e-6, rtol=1e-5):
    """The assembled factor's linearization against R H and -R e (module doc).
    Tolerance: relative to the largest entry of A; a step of 1e-6 differs from
    the analytic derivative by ~1e-9 of it, so 1e-5 only leaves room for the
    round-off of large values (ranges of 2e7 m use a larger step)."""
    assert list(factor.keys()) == keys
    lin = factor.linearize(values)                 # first: the mixtures' E-step is taken here
    assert list(lin.keys()) == keys
    A, b = lin.jacobian()
    e = np.asarray(factor.unwhitenedError(values), float)
    R = _sqrt_info(info)
    w = np.sqrt(weight(np.linalg.norm(R @ e)))
    H = _numerical_blocks(factor, values, eps)
    assert A.shape == (len(e), sum(h.shape[1] for h in H))
    scale = np.abs(A).max()
    assert scale > 0 and np.linalg.norm(e) > 0     # a check at a point where something is measured
    c = 0
    for k, h in zip(keys, H):
        np.testing.assert_allclose(A[:, c:c + h.shape[1]], w * R @ h, rtol=0, atol=rtol * scale,
                                   err_msg=f"block of key {gtsam.DefaultKeyFormatter(k)}")
        c += h.shape[1]
    np.testing.assert_allclose(b, -w * R @ e, rtol=1e-9, atol=1e-12)


def _hold_weights(mix: ScalarMixture) -> ScalarMixture:
    """EM's M-step: the factor holds the E-step weights constant in its
    Jacobian, so the differences must too. The first call (the linearization
    point, made by factor.linearize) fixes the log densities for the rest."""
    first = []

    def held(e):
        if not first:
            first.append(ScalarMixture.log_densities(mix, e))
        return first[0]

    mix.log_densities = held
    return mix


def _mixture(kind):
    mix = ScalarMixture(np.array([0.7, 0.3]), np.array([0.0, 1.5]), np.array([0.4, 3.0]), kind)
    # max: one component, piecewise constant (the point is away from a switch); sum: held
    return _hold_weights(mix) if kind == "sum" else mix


# ------------------------------------------------------------------ one builder each
def test_speed_factor():
    noise, info = _diag([0.05])
    f = speed_factor(X1, V1, 4.0, noise, T_BS.rotation().matrix())
    _check(f, _values(X1=_pose(), V1=np.array([5.0, 1.0, -0.3])), [X1, V1], info)


def test_yaw_factor():
    noise, info = _diag([np.radians(2.0)])
    _check(yaw_factor(X1, 0.3, noise, T_BS.rotation().matrix()), _values(X1=_pose()), [X1], info)


def _satellite():
    return np.array([1.2e7, -3e6, 2.1e7])


def test_pseudorange_factor():
    noise, info = _diag([3.0])
    f = pseudorange_factor(X1, C1, 2.43e7, _satellite(), ARM, noise)
    # ranges of 2e7 m: a step of 1e-3 keeps the difference above their round-off
    _check(f, _values(X1=_pose(), C1=np.array([150.0, 0.4])), [X1, C1], info, eps=1e-3)


def test_pseudorange_factor_with_an_inter_system_bias():
    noise, info = _diag([3.0])
    f = pseudorange_factor(X1, C1, 2.43e7, _satellite(), ARM, noise, C2)
    pose = _pose()
    values = _values(X1=pose, C1=np.array([150.0, 0.4]), C2=np.array([-37.5]))
    _check(f, values, [X1, C1, C2], info, eps=1e-3)
    # the bias adds to the clock's: moving 10 m from one to the other leaves the error
    moved = _values(X1=pose, C1=np.array([160.0, 0.4]), C2=np.array([-47.5]))
    assert f.unwhitenedError(moved)[0] == pytest.approx(f.unwhitenedError(values)[0], abs=1e-6)


@pytest.mark.parametrize("kind", ["sum", "max"])
@pytest.mark.parametrize("isb", [None, 25.0])
def test_mixture_pseudorange_factor(kind, isb):
    f = mixture_pseudorange_factor(X1, C1, 2.43e7, _satellite(), ARM, 3.0, _mixture(kind),
                                   None if isb is None else C2)
    pose = _pose()
    # the clock bias that puts the reading 2 sigmas (6 m) long: both components matter
    bias = 2.43e7 - np.linalg.norm(_satellite() - pose.transformFrom(ARM)) - 6.0 - (isb or 0.0)
    kv = {"X1": pose, "C1": np.array([bias, 0.4])} | ({} if isb is None else {"C2": np.array([isb])})
    keys = [X1, C1] + ([] if isb is None else [C2])
    _check(f, _values(**kv), keys, np.eye(2), eps=1e-3)


def test_range_rate_factor():
    noise, info = _diag([0.1])
    f = range_rate_factor(X1, V1, C1, 12.0, _satellite(), np.array([-1200.0, 2500.0, 300.0]), ARM, noise,
                          omega=np.array([0.02, -0.01, 0.3]))
    _check(f, _values(X1=_pose(), V1=np.array([8.0, -2.0, 0.1]), C1=np.array([150.0, 0.4])), [X1, V1, C1], info,
           eps=1e-3)


def test_clock_between_factor():
    f = clock_between_factor(C1, C2, 0.8, 0.3, 0.05)
    qb, qd, dt = 0.3 ** 2, 0.05 ** 2, 0.8      # two-state clock: white and random-walk frequency noise
    info = np.linalg.inv([[qb * dt + qd * dt ** 3 / 3, qd * dt ** 2 / 2], [qd * dt ** 2 / 2, qd * dt]])
    _check(f, _values(C1=np.array([150.0, 0.4]), C2=np.array([150.9, 0.35])), [C1, C2], info)


def test_tdoa_factor():
    noise, info = _diag([0.3])
    f = tdoa_factor(X1, np.array([120.0, -40.0, 15.0]), np.array([-80.0, 60.0, 8.0]), 11.0, ARM, noise)
    _check(f, _values(X1=_pose()), [X1], info)


def test_constant_velocity_factor():
    dt, q, r = 0.5, 0.8 ** 2, np.radians(5.0) ** 2
    f = constant_velocity_factor(X1, V1, X2, V2, dt, 0.8, np.radians(5.0))
    # rotation random walk; white acceleration on [p; v] (and the factor's 1e-12 regularization)
    I3, Z3 = np.eye(3), np.zeros((3, 3))
    info = np.linalg.inv(np.block([[r * dt * I3, Z3, Z3], [Z3, q * dt ** 3 / 3 * I3, q * dt ** 2 / 2 * I3],
                                   [Z3, q * dt ** 2 / 2 * I3, q * dt * I3]]) + 1e-12 * np.eye(9))
    pi = _pose()
    pj = pi.compose(gtsam.Pose3(gtsam.Rot3.Ypr(0.05, 0.01, -0.02), np.array([2.4, 0.1, 0.05])))
    v = _values(X1=pi, V1=np.array([4.5, 0.5, 0.0]), X2=pj, V2=np.array([4.9, 0.3, 0.1]))
    _check(f, v, [X1, V1, X2, V2], info)


K5 = np.array([400.0, 410.0, 0.5, 320.0, 240.0])
B_P_C = gtsam.Pose3(gtsam.Rot3.Ypr(-np.pi / 2, 0.02, -np.pi / 2), np.array([1.5, 0.1, 1.3]))


def _pose_seeing(point):
    """A body pose whose camera (B_P_C) has `point` 15 m ahead, slightly off axis."""
    cam = gtsam.Pose3(gtsam.Rot3.Ypr(0.1, -0.05, 0.02), np.zeros(3))
    cam = gtsam.Pose3(cam.rotation(), point - cam.rotation().rotate(np.array([0.5, -0.3, 15.0])))
    return cam.compose(B_P_C.inverse())


def test_fixed_projection_factor():
    noise, info = _cov([[1.0, 0.2], [0.2, 1.5]])
    point = np.array([20.0, 8.0, 3.0])
    f = fixed_projection_factor(X1, point, np.array([335.0, 228.0]), K5, B_P_C, noise)
    _check(f, _values(X1=_pose_seeing(point)), [X1], info)


def test_fixed_stereo_factor():
    noise, info = _diag([1.0, 1.0, 1.5])
    point = np.array([20.0, 8.0, 3.0])
    f = fixed_stereo_factor(X1, point, np.array([335.0, 326.0, 228.0]), K5, 0.3, B_P_C, noise)
    _check(f, _values(X1=_pose_seeing(point)), [X1], info)


def test_planar_between_factor():
    noise, info = _cov([[0.04, 0.01, 0.0], [0.01, 0.05, 0.002], [0.0, 0.002, 0.001]])
    f = planar_between_factor(X1, X2, np.array([1.9, 0.3, 0.1]), noise, T_BS)
    pi = _pose()
    pj = pi.compose(gtsam.Pose3(gtsam.Rot3.Ypr(0.12, 0.02, -0.01), np.array([2.0, 0.2, 0.1])))
    _check(f, _values(X1=pi, X2=pj), [X1, X2], info)


def test_plane_factor():
    f = plane_factor(X1, 0.5, 0.05, np.radians(1.0))
    info = np.diag(1.0 / np.array([np.radians(1.0), np.radians(1.0), 0.05]) ** 2)
    _check(f, _values(X1=_pose()), [X1], info)


@pytest.mark.parametrize("kind", ["sum", "max"])
def test_mixture_range_factor(kind):
    beacon = np.array([30.0, -12.0, 4.0])
    pose = _pose(5.0)
    true_range = np.linalg.norm(pose.transformFrom(ARM) - beacon)
    f = mixture_range_factor(X1, L1, true_range + 1.2, ARM, _mixture(kind))   # a long reading
    _check(f, _values(X1=pose, L1=beacon), [X1, L1], np.eye(2))


def _plane_factor_and_values():
    pose, plane = _pose(), gtsam.OrientedPlane3(gtsam.Unit3(np.array([1.0, 0.2, 0.1])), 4.0)
    z = plane.transform(pose).planeCoefficients() + np.array([0.05, -0.04, 0.0, 0.3])
    inner = gtsam.OrientedPlane3Factor(z, nm.Diagonal.Sigmas(np.array([0.01, 0.01, 0.05])), X1, L1)
    v = gtsam.Values()
    v.insert(X1, pose)
    v.insert(L1, plane)
    return inner, v


def test_with_robust_around_a_plane_factor():
    """The planes sensor's robust OrientedPlane3Factor: the inner factor
    whitens (so the outer noise is unit), Cauchy reweights."""
    inner, v = _plane_factor_and_values()
    f = with_robust(inner, [6, 3], nm.Robust.Create(nm.mEstimator.Cauchy.Create(1.0), nm.Unit.Create(3)))
    # unwhitenedError is the inner factor's whitened error: unit information outside
    _check(f, v, [X1, L1], np.eye(3), weight=lambda r: 1.0 / (1.0 + r ** 2))


@pytest.mark.parametrize("kind", ["sum", "max"])
def test_with_mixture_around_gtsam_factors(kind):
    """The rig's `mixture` on any sensor: a 6-row BetweenFactorPose3 with a full
    covariance (two components: 12 rows, component-major) and a barometer on
    (pose, scalar bias), whose keys are of different sizes (6, 1)."""
    cov = np.diag([0.01, 0.01, 0.02, 0.3, 0.3, 0.5]) + 0.002 * np.ones((6, 6))
    pi = _pose()
    pj = pi.compose(gtsam.Pose3(gtsam.Rot3.Ypr(0.1, 0.0, 0.02), np.array([1.0, 0.1, 0.0])))
    meas = gtsam.Pose3(gtsam.Rot3.Ypr(0.2, 0.05, 0.0), np.array([1.3, -0.2, 0.1]))
    between = gtsam.BetweenFactorPose3(X1, X2, meas, nm.Gaussian.Covariance(cov))
    _check(with_mixture(between, _mixture(kind)), _values(X1=pi, X2=pj), [X1, X2], np.eye(12))
    baro = gtsam.BarometricFactor(X1, B1, 95.0, nm.Isotropic.Sigma(1, 0.5))
    v = gtsam.Values()
    v.insert(X1, gtsam.Pose3(gtsam.Rot3(), np.array([3.0, 4.0, 480.0])))
    v.insert(B1, 0.8)
    _check(with_mixture(baro, _mixture(kind)), v, [X1, B1], np.eye(2))


def test_every_custom_factor_builder_is_checked_here():
    """A new builder (a function of the package that calls custom_factor)
    must get its check in this file."""
    here = Path(__file__).read_text()
    builders = set()
    for path in Path(allsource.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef) and any(
                    isinstance(c, ast.Call) and getattr(c.func, "id", None) == "custom_factor"
                    for c in ast.walk(node)):
                builders.add(node.name)
    assert len(builders) >= 15, builders
    missing = sorted(b for b in builders if f"{b}(" not in here.split("def test_every_custom_factor")[0])
    assert not missing, missing
