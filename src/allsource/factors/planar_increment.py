"""Planar odometry composed over an interval: the wheel-odometry counterpart of
the IMU's preintegration.

A twist (vx, vy, wz) held over a step of dt gives an increment d = Exp(u dt)
(`exp`) or d = Pose2(vx dt, vy dt, wz dt) (`earlier_frame`); the increments of
an interval compose to T = d_1 d_2 ... d_n. With right perturbations
(T exp(xi), GTSAM's convention) one step is

    xi_k = Ad(d_k^-1) xi_{k-1} + J_k n_k dt,

n_k the twist's noise and J_k the increment's derivative in its own frame
(Pose2's ExpmapDerivative for `exp`; the heading rotation for
`earlier_frame`), so the covariance propagates as
P_k = A P A^T + dt span J S J^T: a reading's error holds over its whole
interval (`span`), so a reading split between two segments gives each piece
its share of the variance (dt / span of dt = span), not of independent noise. The result is one GTSAM BetweenFactorPose3 (no
Python callback), its out-of-plane motion held by the planar sigmas.
"""

from __future__ import annotations

import math
from typing import Sequence

import gtsam
import numpy as np

# Pose2's tangent [x, y, theta] inside Pose3's [rx, ry, rz, tx, ty, tz]
_IN_POSE3 = [3, 4, 2]


def step(twist: np.ndarray, dt: float, integration: str) -> tuple[gtsam.Pose2, np.ndarray]:
    """The increment of a twist held for dt, and its derivative (3x3) with
    respect to the increment's parameters (twist x dt) in its own frame."""
    u = np.asarray(twist, float) * dt
    if integration == "exp":
        return gtsam.Pose2.Expmap(u), gtsam.Pose2.ExpmapDerivative(u)
    c, s = math.cos(u[2]), math.sin(u[2])
    return gtsam.Pose2(u[0], u[1], u[2]), np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def compose(pieces: Sequence[tuple[np.ndarray, np.ndarray, float, float]], integration: str = "exp"
            ) -> tuple[gtsam.Pose2, np.ndarray]:
    """The composed increment of (twist, twist sigmas, dt, span) pieces, in
    order (`span`: the interval of the reading the piece is part of), and its
    covariance (3x3, Pose2 tangent [x, y, theta])."""
    T = gtsam.Pose2()
    P = np.zeros((3, 3))
    for twist, sigmas, dt, span in pieces:
        d, J = step(twist, dt, integration)
        A = d.inverse().AdjointMap()
        JS = J * (np.asarray(sigmas, float) * math.sqrt(dt * span))
        P = A @ P @ A.T + JS @ JS.T
        T = T.compose(d)
    return T, P


def between_factor(key_a: int, key_b: int, increment: gtsam.Pose2, covariance: np.ndarray,
                   planar_sigma_rad: float, planar_sigma_m: float, robust=None) -> gtsam.BetweenFactorPose3:
    """A BetweenFactorPose3 of a planar increment: x, y and yaw with their
    covariance, roll, pitch and height held by the planar sigmas. `robust`: a
    callable that wraps the Gaussian model (applied to the composition)."""
    C = np.diag(np.r_[planar_sigma_rad, planar_sigma_rad, 0.0, 0.0, 0.0, planar_sigma_m] ** 2)
    C[np.ix_(_IN_POSE3, _IN_POSE3)] = covariance
    model = gtsam.noiseModel.Gaussian.Covariance(0.5 * (C + C.T))
    if robust is not None:
        model = robust(model)
    rel = gtsam.Pose3(gtsam.Rot3.Rz(increment.theta()), np.array([increment.x(), increment.y(), 0.0]))
    return gtsam.BetweenFactorPose3(key_a, key_b, rel, model)
