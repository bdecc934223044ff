"""GNSS pseudo-range and pseudo-range rate (delta-range / Doppler) on a pose
and a two-state receiver clock, and the clock model between two epochs.

Why custom: GTSAM's PseudorangeFactor(Arm) takes a scalar clock-bias key and
its DopplerFactor(Arm) recovers the drift as a finite difference of two
scalar biases. Our receiver clock is one bias block per state holding
[bias (m), drift (m/s)] (c * dt and c * d(dt)/dt), linked by the standard
two-state clock model, which a scalar block cannot carry. The measurement
model is GTSAM's (range plus c * clock bias, lever arm rotated into the
navigation frame; the test checks the residual against PseudorangeFactorArm),
with the clock in metres so the problem stays well scaled. A constellation
that shares another's receiver clock adds its inter-system bias, a scalar
block of its own, to the range (the optional third key).
"""

from __future__ import annotations

import gtsam
import numpy as np

from .heading import _skew
from .custom import custom_factor


def antenna_position(pose: gtsam.Pose3, arm: np.ndarray):
    """p + R arm and its Jacobian w.r.t. the pose's [rotation, translation] (right perturbation)."""
    R = pose.rotation().matrix()
    pa = pose.translation() + R @ arm
    J = np.hstack([-R @ _skew(arm), R])
    return pa, J


def pseudorange_error(pose: gtsam.Pose3, clock: np.ndarray, sat: np.ndarray, rho: float,
                      arm: np.ndarray, jacobians=None, isb: np.ndarray | None = None) -> np.ndarray:
    """e = |sat - (p + R arm)| + clock[0] (+ isb[0]) - rho (m)."""
    pa, Jp = antenna_position(pose, arm)
    d = sat - pa
    r = np.linalg.norm(d)
    e = r + clock[0] - rho + (0.0 if isb is None else isb[0])
    if jacobians is not None:
        u = d / r
        jacobians[0] = (-u @ Jp).reshape(1, 6)
        jacobians[1] = np.array([[1.0, 0.0]])
        if isb is not None:
            jacobians[2] = np.array([[1.0]])
    return np.array([e])


def range_rate_error(pose: gtsam.Pose3, vel: np.ndarray, clock: np.ndarray, sat: np.ndarray,
                     sat_vel: np.ndarray, rate: float, arm: np.ndarray, omega: np.ndarray | None = None,
                     jacobians=None) -> np.ndarray:
    """e = u . (v_sat - v_ant) + clock[1] - rate, u the unit line of sight
    receiver -> satellite, v_ant = v + R (omega x arm) with omega the body
    angular rate when the reading supplies it (as GTSAM's DopplerFactorArm
    takes it), else v."""
    pa, Jp = antenna_position(pose, arm)
    d = sat - pa
    r = np.linalg.norm(d)
    u = d / r
    R = pose.rotation().matrix()
    a = np.zeros(3) if omega is None else np.cross(omega, arm)
    dv = sat_vel - vel - R @ a
    e = u @ dv + clock[1] - rate
    if jacobians is not None:
        # du/dpa = -(I - u u^T) / r ; d(R a)/dw = -R [a]x
        de_dpa = -(dv - u * (u @ dv)) / r
        J0 = de_dpa @ Jp
        J0[:3] += u @ R @ _skew(a)
        jacobians[0] = J0.reshape(1, 6)
        jacobians[1] = (-u).reshape(1, 3)
        jacobians[2] = np.array([[0.0, 1.0]])
    return np.array([e])


def clock_between_error(dt: float, ci: np.ndarray, cj: np.ndarray, jacobians=None) -> np.ndarray:
    """Two-state clock: e = [b_j - b_i - d_i dt, d_j - d_i]."""
    e = np.array([cj[0] - ci[0] - ci[1] * dt, cj[1] - ci[1]])
    if jacobians is not None:
        jacobians[0] = np.array([[-1.0, -dt], [0.0, -1.0]])
        jacobians[1] = np.eye(2)
    return e


def clock_noise(dt: float, bias_rw: float, drift_rw: float) -> gtsam.noiseModel.Base:
    """Process noise of the two-state clock over dt: white frequency noise
    (bias_rw, m/sqrt(s)) and random-walk frequency noise (drift_rw, m/s/sqrt(s))."""
    dt = max(dt, 1e-6)
    qb, qd = bias_rw ** 2, drift_rw ** 2
    Q = np.array([[qb * dt + qd * dt ** 3 / 3, qd * dt ** 2 / 2], [qd * dt ** 2 / 2, qd * dt]])
    return gtsam.noiseModel.Gaussian.Covariance(Q)


def _isb(values, k):
    return values.atVector(k[2]) if len(k) > 2 else None


def pseudorange_factor(pose_key: int, clock_key: int, rho: float, sat, arm, noise,
                       isb_key: int | None = None) -> gtsam.CustomFactor:
    sat, arm = np.asarray(sat, float), np.asarray(arm, float)

    def err(this, values, jac):
        k = this.keys()
        return pseudorange_error(values.atPose3(k[0]), values.atVector(k[1]), sat, rho, arm, jac, _isb(values, k))

    return custom_factor(noise, [pose_key, clock_key] + ([] if isb_key is None else [isb_key]), err)


def mixture_pseudorange_error(pose: gtsam.Pose3, clock: np.ndarray, sat: np.ndarray, rho: float, arm: np.ndarray,
                              sigma: float, mix, jacobians=None, g=None, isb: np.ndarray | None = None) -> np.ndarray:
    """The pseudo-range residual under a scalar Gaussian mixture on
    z = (rho - predicted) / sigma (the reading's own sigma; a component with a
    positive mean is a signal that came the long way, NLOS): one row per
    component, sqrt(g_k) (z - mu_k) / s_k with the sign of predicted - rho,
    the row weights g_k (ScalarMixture.row_weights) held constant in the
    Jacobian (EM's M-step)."""
    jac = None if jacobians is None else [None] * len(jacobians)
    e = pseudorange_error(pose, clock, sat, rho, arm, jac, isb)[0]
    z = -e / sigma
    g = mix.row_weights(z)[0] if g is None else g
    sq = np.sqrt(g) / mix.sigma
    res = -sq * (z - mix.mu)
    if jacobians is not None:
        for i, J in enumerate(jac):
            jacobians[i] = np.outer(sq / sigma, J[0])
    return res


def mixture_pseudorange_factor(pose_key: int, clock_key: int, rho: float, sat, arm, sigma: float, mix,
                               isb_key: int | None = None):
    sat, arm = np.asarray(sat, float), np.asarray(arm, float)

    def err(this, values, jac):
        k = this.keys()
        return mixture_pseudorange_error(values.atPose3(k[0]), values.atVector(k[1]), sat, rho, arm, sigma, mix,
                                         jac, isb=_isb(values, k))

    return custom_factor(mix.noise_model(mix.k), [pose_key, clock_key] + ([] if isb_key is None else [isb_key]),
                         err)


def range_rate_factor(pose_key: int, vel_key: int, clock_key: int, rate: float, sat, sat_vel, arm,
                      noise, omega=None) -> gtsam.CustomFactor:
    sat, sat_vel, arm = (np.asarray(x, float) for x in (sat, sat_vel, arm))
    omega = None if omega is None else np.asarray(omega, float)

    def err(this, values, jac):
        k = this.keys()
        return range_rate_error(values.atPose3(k[0]), values.atVector(k[1]), values.atVector(k[2]),
                                sat, sat_vel, rate, arm, omega, jac)

    return custom_factor(noise, [pose_key, vel_key, clock_key], err)


def clock_between_factor(ki: int, kj: int, dt: float, bias_rw: float, drift_rw: float) -> gtsam.CustomFactor:
    def err(this, values, jac):
        k = this.keys()
        return clock_between_error(dt, values.atVector(k[0]), values.atVector(k[1]), jac)

    return custom_factor(clock_noise(dt, bias_rw, drift_rw), [ki, kj], err)
