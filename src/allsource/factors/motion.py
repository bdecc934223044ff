"""Constant-velocity process factor (used when the rig has no IMU).

GTSAM's ConstantVelocityFactor works on NavState keys; our states keep pose
and velocity as separate variables, so the translational part is a
CustomFactor and the rotational random walk a BetweenFactorPose3 with a loose
translation.
"""

from __future__ import annotations

import gtsam
import numpy as np


def cv_translation_error(dt: float, pose_i: gtsam.Pose3, v_i, pose_j: gtsam.Pose3, v_j,
                         jacobians=None) -> np.ndarray:
    """e = [p_j - p_i - v_i dt ; v_j - v_i] in the navigation frame.

    Pose3 perturbations are [rotation, translation] in the body frame, so
    d p / d xi = [0, R].
    """
    p_i, p_j = pose_i.translation(), pose_j.translation()
    e = np.concatenate([p_j - p_i - v_i * dt, v_j - v_i])
    if jacobians is not None:
        Ri, Rj = pose_i.rotation().matrix(), pose_j.rotation().matrix()
        I3, Z3 = np.eye(3), np.zeros((3, 3))
        jacobians[0] = np.block([[Z3, -Ri], [Z3, Z3]])
        jacobians[1] = np.vstack([-dt * I3, -I3])
        jacobians[2] = np.block([[Z3, Rj], [Z3, Z3]])
        jacobians[3] = np.vstack([Z3, I3])
    return e


def cv_noise(dt: float, accel_density: float) -> gtsam.noiseModel.Base:
    """White-noise-acceleration covariance of [position; velocity] over dt."""
    q = accel_density ** 2
    I3 = np.eye(3)
    cov = np.block([[q * dt ** 3 / 3 * I3, q * dt ** 2 / 2 * I3],
                    [q * dt ** 2 / 2 * I3, q * dt * I3]])
    return gtsam.noiseModel.Gaussian.Covariance(cov + 1e-12 * np.eye(6))


def constant_velocity_factors(xi: int, vi: int, xj: int, vj: int, dt: float,
                              accel_density: float, rot_density_rad: float) -> list:
    def err(this: gtsam.CustomFactor, values: gtsam.Values, jac):
        k = this.keys()
        return cv_translation_error(dt, values.atPose3(k[0]), values.atVector(k[1]),
                                    values.atPose3(k[2]), values.atVector(k[3]), jac)

    dt = max(dt, 1e-6)
    trans = gtsam.CustomFactor(cv_noise(dt, accel_density), [xi, vi, xj, vj], err)
    rot_sigma = rot_density_rad * np.sqrt(dt)
    rot = gtsam.BetweenFactorPose3(
        xi, xj, gtsam.Pose3(),
        gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, rot_sigma), np.full(3, 1e6)]))
    return [trans, rot]
