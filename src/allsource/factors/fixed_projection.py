"""Projection of a landmark held fixed (feature maturity stage 3).

GTSAM's projection factors all take the landmark as a variable; with the
point fixed the factor touches only the body pose, so a mature landmark no
longer adds a variable (and its fill-in) to the Bayes tree. A prior with a
tiny sigma on the landmark would keep the variable and save nothing, hence
this CustomFactor. Camera frame: z along the optical axis, x right, y down.
"""

from __future__ import annotations

import gtsam
import numpy as np

from .heading import _skew
from .custom import custom_factor


def _camera_point(pose: gtsam.Pose3, body_P_cam: gtsam.Pose3, point: np.ndarray):
    """Point in the camera frame and d(point_c)/d(body pose) (right perturbation)."""
    cam = pose.compose(body_P_cam)
    Rc = cam.rotation().matrix()
    pc = Rc.T @ (np.asarray(point, float) - cam.translation())
    # camera right perturbation xi_c: d pc = [pc]x w_c - v_c; xi_c = Ad(body_P_cam^-1) xi_body
    d_pc_dxic = np.hstack([_skew(pc), -np.eye(3)])
    return pc, d_pc_dxic @ body_P_cam.inverse().AdjointMap()


def fixed_projection_error(pose: gtsam.Pose3, point: np.ndarray, measured: np.ndarray,
                           K: np.ndarray, body_P_cam: gtsam.Pose3, jacobians=None) -> np.ndarray:
    """e = pi(K, point in camera) - measured, K = (fx, fy, s, cx, cy)."""
    fx, fy, s, cx, cy = K
    pc, J_pc = _camera_point(pose, body_P_cam, point)
    x, y, z = pc
    z = z if abs(z) > 1e-9 else 1e-9  # behind/at the camera: large error, no division by zero
    xn, yn = x / z, y / z
    e = np.array([fx * xn + s * yn + cx, fy * yn + cy]) - measured
    if jacobians is not None:
        d_n = np.array([[1 / z, 0, -xn / z], [0, 1 / z, -yn / z]])
        d_uv = np.array([[fx, s], [0, fy]]) @ d_n
        jacobians[0] = d_uv @ J_pc
    return e


def fixed_stereo_error(pose: gtsam.Pose3, point: np.ndarray, measured: np.ndarray,
                       K: np.ndarray, baseline: float, body_P_cam: gtsam.Pose3,
                       jacobians=None) -> np.ndarray:
    """e = (uL, uR, v) of the fixed point - measured (left camera at body_P_cam,
    right camera `baseline` metres along the left camera's x axis). Skew is
    ignored, as GTSAM's StereoCamera does."""
    fx, fy, _, cx, cy = K
    s = 0.0
    pc, J_pc = _camera_point(pose, body_P_cam, point)
    x, y, z = pc
    z = z if abs(z) > 1e-9 else 1e-9
    e = np.array([fx * x / z + s * y / z + cx, fx * (x - baseline) / z + s * y / z + cx,
                  fy * y / z + cy]) - measured
    if jacobians is not None:
        d = np.array([[fx / z, s / z, -(fx * x + s * y) / z ** 2],
                      [fx / z, s / z, -(fx * (x - baseline) + s * y) / z ** 2],
                      [0, fy / z, -fy * y / z ** 2]])
        jacobians[0] = d @ J_pc
    return e


def fixed_projection_factor(pose_key: int, point, measured, K, body_P_cam: gtsam.Pose3,
                            noise) -> gtsam.CustomFactor:
    point = np.asarray(point, float).copy()
    measured = np.asarray(measured, float).copy()
    K = np.asarray(K, float).copy()

    def err(this, values, jac):
        return fixed_projection_error(values.atPose3(this.keys()[0]), point, measured, K, body_P_cam, jac)

    return custom_factor(noise, [pose_key], err)


def fixed_stereo_factor(pose_key: int, point, measured, K, baseline: float,
                        body_P_cam: gtsam.Pose3, noise) -> gtsam.CustomFactor:
    point = np.asarray(point, float).copy()
    measured = np.asarray(measured, float).copy()
    K = np.asarray(K, float).copy()

    def err(this, values, jac):
        return fixed_stereo_error(values.atPose3(this.keys()[0]), point, measured, K, baseline,
                                  body_P_cam, jac)

    return custom_factor(noise, [pose_key], err)
