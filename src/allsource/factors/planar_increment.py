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
its share of the variance, not that of independent noise. The result is one
GTSAM BetweenFactorPose3 (no Python callback), its out-of-plane motion held by
the planar sigmas.
"""

from __future__ import annotations

import gtsam
import numpy as np

# Pose2's tangent [x, y, theta] inside Pose3's [rx, ry, rz, tx, ty, tz]
_IN_POSE3 = [3, 4, 2]


def _arc_terms(th: np.ndarray):
    """sin(th)/th and (1 - cos(th))/th, with their series below 1e-3 rad; and
    th where it is not small (1 where it is), for the divisions."""
    small = np.abs(th) < 1e-3
    t = np.where(small, 1.0, th)
    a = np.where(small, 1 - th ** 2 / 6, np.sin(th) / t)
    b = np.where(small, th / 2 - th ** 3 / 24, (1 - np.cos(th)) / t)
    return a, b, small, t


def _right_jacobian(u: np.ndarray) -> np.ndarray:
    """Pose2's ExpmapDerivative of each row of u (n x 3), GTSAM's right
    Jacobian (more accurate than GTSAM's own below 1e-5 rad)."""
    r1, r2, th = u[:, 0], u[:, 1], u[:, 2]
    s, c = np.sin(th), np.cos(th)
    a, b, small, t = _arc_terms(th)
    J = np.zeros((len(u), 3, 3))
    J[:, 0, 0] = J[:, 1, 1] = a
    J[:, 0, 1], J[:, 1, 0] = b, -b
    J[:, 0, 2] = np.where(small, -r2 / 2 + r1 * th / 6 + r2 * th ** 2 / 24, (th * r1 - r2 + r2 * c - r1 * s) / t ** 2)
    J[:, 1, 2] = np.where(small, r1 / 2 + r2 * th / 6 - r1 * th ** 2 / 24, (r1 + th * r2 - r1 * c - r2 * s) / t ** 2)
    J[:, 2, 2] = 1.0
    return J


def _adjoint(x: np.ndarray, y: np.ndarray, th: np.ndarray) -> np.ndarray:
    """Pose2's AdjointMap of each pose (x, y, th)."""
    c, s = np.cos(th), np.sin(th)
    A = np.zeros((len(th), 3, 3))
    A[:, 0, 0], A[:, 0, 1], A[:, 0, 2] = c, -s, y
    A[:, 1, 0], A[:, 1, 1], A[:, 1, 2] = s, c, -x
    A[:, 2, 2] = 1.0
    return A


def compose(twists: np.ndarray, sigmas: np.ndarray, dt: np.ndarray, span: np.ndarray,
            integration: str = "exp") -> tuple[gtsam.Pose2, np.ndarray]:
    """The composed increment of n pieces, in order: twist and twist sigmas
    (n x 3), duration dt and the interval of the reading each is part of
    (`span`, n); and its covariance (3x3, Pose2 tangent [x, y, theta]).
    Vectorized over the pieces (a Python loop of GTSAM calls made the cost
    follow the odometry's rate); tests check it against GTSAM's Pose2."""
    u = np.asarray(twists, float) * np.asarray(dt, float)[:, None]
    th = u[:, 2]
    if integration == "exp":
        a, b, _, _ = _arc_terms(th)
        dx, dy = a * u[:, 0] - b * u[:, 1], b * u[:, 0] + a * u[:, 1]
        J = _right_jacobian(u)
    else:
        dx, dy = u[:, 0], u[:, 1]
        c, s = np.cos(th), np.sin(th)
        J = np.zeros((len(th), 3, 3))
        J[:, 0, 0] = J[:, 1, 1] = c
        J[:, 0, 1], J[:, 1, 0] = s, -s
        J[:, 2, 2] = 1.0
    heading = np.cumsum(th)
    before = heading - th   # the heading each piece starts from
    cb, sb = np.cos(before), np.sin(before)
    X, Y = np.cumsum(cb * dx - sb * dy), np.cumsum(sb * dx + cb * dy)
    # xi_n = Ad(T_n^-1) sum_k Ad(T_k) J_k n_k: each piece's noise carried to the end frame
    scale = np.sqrt(np.asarray(dt, float) * np.asarray(span, float))
    JS = J * (np.asarray(sigmas, float) * scale[:, None])[:, None, :]
    G = _adjoint(X, Y, heading) @ JS
    M = np.einsum("nij,nkj->ik", G, G)
    T = gtsam.Pose2(float(X[-1]), float(Y[-1]), float(heading[-1]))
    A = T.inverse().AdjointMap()
    return T, A @ M @ A.T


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
