"""Numerical Jacobian checks of every custom factor in factors/."""

import gtsam
import numpy as np
import pytest

from allsource.factors.heading import _skew, yaw_error, yaw_factor
from allsource.factors.motion import constant_velocity_factor, cv_error
from allsource.factors.speed import speed_error
from conftest import numerical_jacobians

RNG = np.random.default_rng(3)


def _pose():
    return gtsam.Pose3(gtsam.Rot3.Expmap(RNG.normal(0, 0.4, 3)), RNG.normal(0, 5, 3))


@pytest.mark.parametrize("trial", range(5))
def test_yaw_jacobian(trial):
    pose = _pose()
    R_bs = gtsam.Rot3.Expmap(RNG.normal(0, 0.3, 3)).matrix() if trial % 2 else np.eye(3)
    f = lambda p: yaw_error(p, 0.3, R_bs)  # noqa: E731
    H = [None]
    yaw_error(pose, 0.3, R_bs, H)
    (Hn,) = numerical_jacobians(f, [pose])
    np.testing.assert_allclose(H[0], Hn, atol=1e-6)


def test_yaw_value_and_wrap():
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(np.pi - 0.01, 0.0, 0.0), np.zeros(3))
    e = yaw_error(pose, -np.pi + 0.01, np.eye(3))
    assert abs(e[0] + 0.02) < 1e-12  # wrapped, not 2 pi - 0.02
    f = yaw_factor(1, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1))
    v = gtsam.Values(); v.insert(1, gtsam.Pose3(gtsam.Rot3.Yaw(0.05), np.zeros(3)))
    assert abs(f.unwhitenedError(v)[0] - 0.05) < 1e-12


@pytest.mark.parametrize("trial", range(5))
def test_speed_jacobian(trial):
    pose, vel = _pose(), RNG.normal(0, 5, 3)
    R_bs = gtsam.Rot3.Expmap(RNG.normal(0, 0.3, 3)).matrix() if trial % 2 else np.eye(3)
    H = [None, None]
    speed_error(pose, vel, 4.0, R_bs, H)
    Hn = numerical_jacobians(lambda p, v: speed_error(p, v, 4.0, R_bs), [pose, vel])
    np.testing.assert_allclose(H[0], Hn[0], atol=1e-6)
    np.testing.assert_allclose(H[1], Hn[1], atol=1e-6)


@pytest.mark.parametrize("trial", range(3))
def test_constant_velocity_jacobian(trial):
    pi, pj, vi, vj = _pose(), _pose(), RNG.normal(0, 3, 3), RNG.normal(0, 3, 3)
    H = [None] * 4
    cv_error(0.7, pi, vi, pj, vj, H)
    Hn = numerical_jacobians(lambda a, b, c, d: cv_error(0.7, a, b, c, d), [pi, vi, pj, vj])
    for a, b in zip(H, Hn):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_constant_velocity_zero_error_on_straight_motion():
    fs = [constant_velocity_factor(1, 2, 3, 4, 0.5, 0.5, 0.1)]
    v = gtsam.Values()
    v.insert(1, gtsam.Pose3()); v.insert(2, np.array([2.0, 0, 0]))
    v.insert(3, gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0, 0]))); v.insert(4, np.array([2.0, 0, 0]))
    assert all(f.error(v) < 1e-9 for f in fs)


@pytest.mark.parametrize("trial", range(4))
def test_yaw_factor_equals_explicit_products(trial):
    """The factor's skew made once gives the explicit -R [x_s]x product's
    Jacobian to the bit (the online figures must not move)."""
    pose = _pose()
    R_bs = gtsam.Rot3.Expmap(RNG.normal(0, 0.3, 3)).matrix() if trial % 2 else np.eye(3)
    R = pose.rotation().matrix()
    c = R @ R_bs[:, 0]
    dyaw_dc = np.array([-c[1], c[0], 0.0]) / max(c[0] ** 2 + c[1] ** 2, 1e-12)
    J_ref = np.hstack([dyaw_dc @ (-R @ _skew(R_bs[:, 0])), np.zeros(3)]).reshape(1, 6)
    f = yaw_factor(1, 0.3, gtsam.noiseModel.Unit.Create(1), R_bs)
    v = gtsam.Values()
    v.insert(1, pose)
    np.testing.assert_array_equal(f.linearize(v).jacobian()[0], J_ref)
    np.testing.assert_array_equal(f.unwhitenedError(v), yaw_error(pose, 0.3, R_bs))
