"""Gaussian-mixture position factor, re-weighted by EM (paper III-B.6).

A map-matching magnetometer reports up to 20 candidate positions (signal
peaks), at most one of them true. Each peak k is a Gaussian N(mu_k, S) on
the sensor position; a "none is true" hypothesis with weight `null_weight`
and a broad density (a Gaussian of sigma `null_sigma` evaluated at its
centre) absorbs readings that match no peak.

The E-step is the one every mixture of the project shares
(noise/scalar_mixture.py `posterior_weights`): `kind: max` keeps only the
most likely peak (a max-mixture). EM: every time iSAM2 linearises the factor (the E-step at the current
estimate) the responsibilities
    w_k = pi_k N(p; mu_k, S) / (pi_0 u_0 + sum_j pi_j N(p; mu_j, S))
are recomputed, and the factor is the weighted least-squares M-step
    sum_k w_k |L (p - mu_k)|^2,   L^T L = S^-1,
i.e. the stacked residual [sqrt(w_k) L (p - mu_k)]_k. The weights are held
constant in the Jacobian (that is what makes it EM, and what the Jacobian
test checks). Repeated re-linearisation moves the estimate to the peak
consistent with the other sensors.
"""

from __future__ import annotations

import gtsam
import numpy as np

from ..factors.custom import custom_factor
from ..factors.gnss import antenna_position
from .scalar_mixture import posterior_weights


def responsibilities(p: np.ndarray, means: np.ndarray, L: np.ndarray, prior: np.ndarray,
                     null_weight: float, null_sigma: float, kind: str = "sum") -> np.ndarray:
    """Posterior weight of each peak at position p (the null hypothesis takes
    the rest); kind max: only the most likely peak (or none)."""
    r = (means - p) @ L.T                      # (K, 3) whitened offsets
    logdet = np.sum(np.log(np.abs(np.diag(L))))  # log |S^-1/2|
    logn = -0.5 * np.sum(r ** 2, axis=1) + logdet - 1.5 * np.log(2 * np.pi) + np.log(prior)
    terms = list(logn)
    if null_weight > 0:
        terms.append(np.log(null_weight) - 3 * np.log(null_sigma) - 1.5 * np.log(2 * np.pi))
    return posterior_weights(np.asarray(terms), kind)[:len(means)]


def sensor_position(pose: gtsam.Pose3, arm: np.ndarray, vel=None, dt: float = 0.0):
    """Sensor position dt after the state, p + R arm + v dt, and its Jacobian in the pose."""
    pa, Jp = antenna_position(pose, arm)
    if vel is not None:
        pa = pa + dt * np.asarray(vel, float)
    return pa, Jp


def mixture_error(pose: gtsam.Pose3, means: np.ndarray, L: np.ndarray, arm: np.ndarray,
                  weights: np.ndarray, jacobians=None, vel=None, dt: float = 0.0) -> np.ndarray:
    """Stacked [sqrt(w_k) L (p_s - mu_k)] for the sensor position p_s = p + R arm
    (+ v dt for a reading dt after the state it is attached to)."""
    pa, Jp = sensor_position(pose, arm, vel, dt)
    sw = np.sqrt(weights)[:, None]
    e = (sw * ((pa - means) @ L.T)).reshape(-1)
    if jacobians is not None:
        jacobians[0] = np.vstack([s * (L @ Jp) for s in sw[:, 0]])
        if vel is not None:
            jacobians[1] = np.vstack([s * (dt * L) for s in sw[:, 0]])
    return e


class MixturePositionFactor:
    """Builds the CustomFactor and keeps the last weights (for inspection and tests)."""

    def __init__(self, pose_key: int, means, cov: np.ndarray, noise_unit: gtsam.noiseModel.Base,
                 arm=None, prior=None, null_weight: float = 0.05, null_sigma: float = 100.0,
                 vel_key: int | None = None, dt: float = 0.0, kind: str = "sum"):
        """vel_key, dt: a reading dt after the state it is attached to (its
        position bridged by the state's velocity; the acceleration term, under
        0.13 m for 1 m/s^2 over 0.5 s, is left out)."""
        self.means = np.asarray(means, float).reshape(-1, 3)
        K = len(self.means)
        if K == 0:
            raise ValueError("a mixture needs at least one component")
        self.L = np.linalg.inv(np.linalg.cholesky(np.asarray(cov, float)))  # L^T L = S^-1
        self.arm = np.zeros(3) if arm is None else np.asarray(arm, float)
        p = np.full(K, 1.0 / K) if prior is None else np.asarray(prior, float)
        self.prior = (1.0 - null_weight) * p / p.sum()
        self.null_weight = float(null_weight)
        self.null_sigma = float(null_sigma)
        self.kind = kind
        self.weights = np.full(K, 1.0 / K)
        self.dt = float(dt) if vel_key is not None else 0.0
        keys = [pose_key] if vel_key is None else [pose_key, vel_key]
        self.factor = custom_factor(noise_unit, keys, self._err)

    def _err(self, this, values, jac):
        keys = this.keys()
        pose = values.atPose3(keys[0])
        vel = values.atVector(keys[1]) if len(keys) > 1 else None
        pa, _ = sensor_position(pose, self.arm, vel, self.dt)
        self.weights = responsibilities(pa, self.means, self.L, self.prior, self.null_weight, self.null_sigma,
                                        self.kind)
        return mixture_error(pose, self.means, self.L, self.arm, self.weights, jac, vel, self.dt)
