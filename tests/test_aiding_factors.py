"""Numerical Jacobian checks of the aiding-sensor custom factors, and their
values against GTSAM's own factors where one exists."""

import gtsam
import numpy as np
import pytest

from allsource.factors.gnss import (clock_between_error, clock_noise, pseudorange_error,
                                    range_rate_error)
from allsource.factors.heading import _skew, wrap_angle
from allsource.factors.planar import planar_between_error, planar_between_factor
from allsource.factors.tdoa import tdoa_error
from allsource.factors.whitened import whitened_error, with_robust
from conftest import numerical_jacobians

RNG = np.random.default_rng(17)
C = 299792458.0


def _pose():
    return gtsam.Pose3(gtsam.Rot3.Expmap(RNG.normal(0, 0.4, 3)), RNG.normal(0, 50, 3))


def _check(f, args, H, atol=1e-6, eps=1e-6):
    Hn = numerical_jacobians(f, args, eps)
    for a, b in zip(H, Hn):
        np.testing.assert_allclose(a, b, atol=atol, rtol=1e-5)


@pytest.mark.parametrize("trial", range(4))
def test_pseudorange_jacobian(trial):
    pose, clock = _pose(), RNG.normal(0, 100, 2)
    sat = RNG.normal(0, 1.5e7, 3) + [0, 0, 2e7]
    arm = RNG.normal(0, 1, 3) if trial % 2 else np.zeros(3)
    H = [None, None]
    pseudorange_error(pose, clock, sat, 2.1e7, arm, H)
    # ranges of 2e7 m: a larger step keeps the difference above round-off
    _check(lambda p, c: pseudorange_error(p, c, sat, 2.1e7, arm), [pose, clock], H, atol=5e-5, eps=1e-4)


def test_pseudorange_matches_gtsam_pseudorange_factor_arm():
    """Same model as GTSAM's PseudorangeFactorArm, whose clock is in seconds."""
    pose, arm = _pose(), np.array([0.5, 0.1, 1.2])
    sat, rho, b_m = np.array([1.2e7, -3e6, 2.1e7]), 2.3e7, 321.0
    ours = pseudorange_error(pose, np.array([b_m, 0.4]), sat, rho, arm)[0]
    f = gtsam.PseudorangeFactorArm(1, 2, rho, sat, arm, 0.0, gtsam.noiseModel.Unit.Create(1))
    v = gtsam.Values(); v.insert(1, pose); v.insert(2, b_m / C)
    assert abs(ours - f.unwhitenedError(v)[0]) < 1e-3  # metres out of ~2e7 (measured 4.5e-5: round-off)


@pytest.mark.parametrize("trial", range(4))
def test_range_rate_jacobian(trial):
    pose, vel, clock = _pose(), RNG.normal(0, 10, 3), RNG.normal(0, 2, 2)
    sat, sat_v = np.array([1e7, 5e6, 2e7]), RNG.normal(0, 3000, 3)
    arm = RNG.normal(0, 1, 3) if trial % 2 else np.zeros(3)
    omega = RNG.normal(0, 0.5, 3) if trial >= 2 else None
    H = [None] * 3
    range_rate_error(pose, vel, clock, sat, sat_v, 12.0, arm, omega, H)
    _check(lambda p, v, c: range_rate_error(p, v, c, sat, sat_v, 12.0, arm, omega), [pose, vel, clock], H)


def test_range_rate_value():
    """A receiver at rest under a satellite moving straight away at 100 m/s, drift 3 m/s: rate 103."""
    e = range_rate_error(gtsam.Pose3(), np.zeros(3), np.array([0.0, 3.0]), np.array([0, 0, 2e7]),
                         np.array([0, 0, 100.0]), 103.0, np.zeros(3))
    assert abs(e[0]) < 1e-9


def test_clock_between_jacobian_and_noise():
    ci, cj = RNG.normal(0, 10, 2), RNG.normal(0, 10, 2)
    H = [None, None]
    clock_between_error(0.8, ci, cj, H)
    _check(lambda a, b: clock_between_error(0.8, a, b), [ci, cj], H)
    Q = np.linalg.inv(clock_noise(2.0, 0.1, 0.01).information())
    np.testing.assert_allclose(Q, [[0.01 * 2 + 1e-4 * 8 / 3, 1e-4 * 2], [1e-4 * 2, 1e-4 * 2]], rtol=1e-9)


@pytest.mark.parametrize("trial", range(4))
def test_tdoa_jacobian_and_value(trial):
    pose = _pose()
    b1, b2 = RNG.normal(0, 500, 3), RNG.normal(0, 500, 3)
    arm = RNG.normal(0, 1, 3) if trial % 2 else np.zeros(3)
    H = [None]
    tdoa_error(pose, b1, b2, 3.0, arm, H)
    _check(lambda p: tdoa_error(p, b1, b2, 3.0, arm), [pose], H)
    pa = pose.transformFrom(arm)
    assert abs(tdoa_error(pose, b1, b2, np.linalg.norm(b1 - pa) - np.linalg.norm(b2 - pa), arm)[0]) < 1e-9


@pytest.mark.parametrize("trial", range(4))
def test_planar_between_jacobian(trial):
    pi, pj = _pose(), _pose()
    T = gtsam.Pose3(gtsam.Rot3.Expmap(RNG.normal(0, 0.2, 3)), RNG.normal(0, 1, 3)) if trial % 2 else gtsam.Pose3()
    R_bs, t_bs = T.rotation().matrix(), T.translation()
    meas = RNG.normal(0, 2, 3)
    H = [None, None]
    planar_between_error(pi, pj, meas, R_bs, t_bs, H)
    _check(lambda a, b: planar_between_error(a, b, meas, R_bs, t_bs), [pi, pj], H)


def test_planar_between_ignores_altitude_roll_pitch():
    """Moving pose j in z, or tilting it about its own x axis (roll), leaves
    the error unchanged; a pose at 30 deg yaw moved 1 m along its heading
    reads (1, 0, 0) from an unrotated one at the origin."""
    pi = gtsam.Pose3()
    pj = gtsam.Pose3(gtsam.Rot3.Yaw(0.5), np.array([3.0, 1.0, 0.0]))
    m = np.array([0.3, -0.2, 0.1])
    e0 = planar_between_error(pi, pj, m, np.eye(3), np.zeros(3))
    up = gtsam.Pose3(pj.rotation(), pj.translation() + [0, 0, 7.0])
    rolled = gtsam.Pose3(gtsam.Rot3.Ypr(0.5, 0.2, 0.3), pj.translation())  # same yaw, tilted
    np.testing.assert_allclose(planar_between_error(pi, up, m, np.eye(3), np.zeros(3)), e0, atol=1e-12)
    np.testing.assert_allclose(planar_between_error(pi, rolled, m, np.eye(3), np.zeros(3)), e0, atol=1e-12)
    a = gtsam.Pose3(gtsam.Rot3.Yaw(np.pi / 6), np.zeros(3))
    b = gtsam.Pose3(gtsam.Rot3.Yaw(np.pi / 6), np.array([np.cos(np.pi / 6), np.sin(np.pi / 6), 0.4]))
    np.testing.assert_allclose(planar_between_error(a, b, np.array([1.0, 0, 0]), np.eye(3), np.zeros(3)),
                               0, atol=1e-12)


def test_whitened_wrapper_matches_inner_factor():
    """The robust wrapper of OrientedPlane3Factor: same whitened error and
    Jacobians as the inner factor (numerically checked too)."""
    pose, plane = _pose(), gtsam.OrientedPlane3(gtsam.Unit3(np.array([1.0, 0.2, 0.1])), 4.0)
    z = plane.transform(pose).planeCoefficients() + np.array([0.01, -0.02, 0.0, 0.1])
    inner = gtsam.OrientedPlane3Factor(z, gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.05])), 1, 2)
    v = gtsam.Values(); v.insert(1, pose); v.insert(2, plane)
    H = [None, None]
    e = whitened_error(inner, v, [6, 3], H)
    np.testing.assert_allclose(e, inner.whitenedError(v), atol=1e-12)

    def f(p, pl):
        vv = gtsam.Values(); vv.insert(1, p); vv.insert(2, pl)
        return whitened_error(inner, vv, [6, 3])
    _check(f, [pose, plane], H, atol=1e-5)
    rob = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(1.0),
                                         gtsam.noiseModel.Unit.Create(3))
    wrapped = with_robust(inner, [6, 3], rob)
    assert wrapped.error(v) < inner.error(v)  # a large residual is down-weighted


def test_sagnac_correction_matches_the_closed_form():
    """Rotating the satellite by w_E tau changes the range by w_E/c (x_s y_r - y_s x_r)
    to first order (tens of metres), and the ENU conversion keeps ranges."""
    import pymap3d
    from allsource.rig import Origin
    from allsource.geodesy import C_LIGHT, OMEGA_E, ecef_to_nav, pseudorange_value, sagnac_corrected
    origin = Origin(lat_deg=40.3487, lon_deg=-74.659, alt_m=30.0)
    rx = np.array(pymap3d.geodetic2ecef(origin.lat_deg, origin.lon_deg, origin.alt_m))
    sat = np.array([-1.2e7, -1.9e7, 1.4e7])
    corr, _ = sagnac_corrected(sat, rx)
    d_range = np.linalg.norm(corr - rx) - np.linalg.norm(sat - rx)
    closed = OMEGA_E / C_LIGHT * (sat[0] * rx[1] - sat[1] * rx[0])
    assert abs(closed) > 5.0                       # a correction that matters (measured 19.7 m)
    assert abs(d_range - closed) < 1e-3
    v = pseudorange_value(2.2e7, sat, rx, origin)
    assert abs(np.linalg.norm(v[1:4]) - np.linalg.norm(corr - rx)) < 1e-3  # receiver at the ENU origin
    np.testing.assert_allclose(ecef_to_nav(rx, origin), 0, atol=1e-6)


def _planar_reference(pose, R_bs, t_bs):
    """`_planar` as the explicit products (-R [x_s]x, stacked), no precomputed skews."""
    R = pose.rotation().matrix()
    c = R @ R_bs[:, 0]
    n2 = max(c[0] ** 2 + c[1] ** 2, 1e-12)
    dyaw = np.hstack([np.array([-c[1], c[0], 0.0]) / n2 @ (-R @ _skew(R_bs[:, 0])), np.zeros(3)])
    Jxy = np.hstack([-R @ _skew(t_bs), R])[:2]
    return (pose.translation() + R @ t_bs)[:2], np.arctan2(c[1], c[0]), Jxy, dyaw


@pytest.mark.parametrize("trial", range(4))
def test_planar_between_factor_equals_explicit_products(trial):
    """The factor's skews made once give the explicit products' error and
    Jacobians to the bit (the online figures must not move)."""
    pi, pj = _pose(), _pose()
    T = gtsam.Pose3(gtsam.Rot3.Expmap(RNG.normal(0, 0.2, 3)), RNG.normal(0, 1, 3)) if trial % 2 else gtsam.Pose3()
    R_bs, t_bs = T.rotation().matrix(), np.asarray(T.translation(), float)
    meas = RNG.normal(0, 2, 3)
    xy_i, yaw_i, Jxy_i, dyaw_i = _planar_reference(pi, R_bs, t_bs)
    xy_j, yaw_j, Jxy_j, dyaw_j = _planar_reference(pj, R_bs, t_bs)
    c, s = np.cos(yaw_i), np.sin(yaw_i)
    C, dC, d = np.array([[c, s], [-s, c]]), np.array([[-s, c], [-c, -s]]), xy_j - xy_i
    e_ref = np.r_[C @ d - meas[:2], wrap_angle(yaw_j - yaw_i - meas[2])]
    Ji = np.vstack([np.outer(dC @ d, dyaw_i) - C @ Jxy_i, -dyaw_i])
    Jj = np.vstack([C @ Jxy_j, dyaw_j])
    f = planar_between_factor(1, 2, meas, gtsam.noiseModel.Unit.Create(3), T)
    v = gtsam.Values()
    v.insert(1, pi)
    v.insert(2, pj)
    np.testing.assert_array_equal(f.unwhitenedError(v), e_ref)
    lin = f.linearize(v)
    np.testing.assert_array_equal(lin.jacobian()[0], np.hstack([Ji, Jj]))
