"""Constant-velocity process factor (used when the rig has no IMU).

GTSAM's ConstantVelocityFactor works on NavState keys; our states keep pose
and velocity as separate variables, so this is a CustomFactor on
(pose_i, vel_i, pose_j, vel_j) with error
  [Log(R_i^T R_j) ; p_j - p_i - v_i dt ; v_j - v_i]
(rotation random walk, white-noise acceleration).
"""

from __future__ import annotations

import gtsam
import numpy as np
from .custom import custom_factor


def cv_error(dt: float, pose_i: gtsam.Pose3, v_i, pose_j: gtsam.Pose3, v_j,
             jacobians=None) -> np.ndarray:
    """Pose3 perturbations are [rotation, translation] in the body frame, so
    d p / d xi = [0, R]; d Log(R_i^T R_j) = Jr^-1 (dw_j - R_j^T R_i dw_i)."""
    Ri, Rj = pose_i.rotation(), pose_j.rotation()
    Rij = Ri.between(Rj)
    er = gtsam.Rot3.Logmap(Rij)
    p_i, p_j = pose_i.translation(), pose_j.translation()
    e = np.concatenate([er, p_j - p_i - v_i * dt, v_j - v_i])
    if jacobians is not None:
        # filled in place: np.block would cost twice the rest of the callback
        Jinv = gtsam.Rot3.LogmapDerivative(er)
        J0, J1, J2, J3 = np.zeros((9, 6)), np.zeros((9, 3)), np.zeros((9, 6)), np.zeros((9, 3))
        J0[:3, :3] = -Jinv @ Rij.matrix().T
        J0[3:6, 3:] = -Ri.matrix()
        J1[3:6] = -dt * np.eye(3)
        J1[6:] = -np.eye(3)
        J2[:3, :3] = Jinv
        J2[3:6, 3:] = Rj.matrix()
        J3[6:] = np.eye(3)
        jacobians[0], jacobians[1], jacobians[2], jacobians[3] = J0, J1, J2, J3
    return e


def cv_noise(dt: float, accel_density, rot_density: float) -> gtsam.noiseModel.Base:
    """Covariance over dt: rotation random walk, and white acceleration on [p; v]
    (`accel_density`: one for every axis, or east, north, up)."""
    Q = np.diag(np.broadcast_to(np.square(accel_density), 3))
    I3, Z3 = np.eye(3), np.zeros((3, 3))
    cov = np.block([[rot_density ** 2 * dt * I3, Z3, Z3],
                    [Z3, Q * dt ** 3 / 3, Q * dt ** 2 / 2],
                    [Z3, Q * dt ** 2 / 2, Q * dt]])
    return gtsam.noiseModel.Gaussian.Covariance(cov + 1e-12 * np.eye(9))


def constant_velocity_factor(xi: int, vi: int, xj: int, vj: int, dt: float,
                             accel_density, rot_density_rad: float) -> gtsam.CustomFactor:
    dt = max(dt, 1e-6)

    def err(this: gtsam.CustomFactor, values: gtsam.Values, jac):
        k = this.keys()
        return cv_error(dt, values.atPose3(k[0]), values.atVector(k[1]),
                        values.atPose3(k[2]), values.atVector(k[3]), jac)

    return custom_factor(cv_noise(dt, accel_density, rot_density_rad), [xi, vi, xj, vj], err)
