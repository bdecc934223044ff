"""Relative pose in the ground plane between two states (a 2D lidar's scan
matching): x, y and yaw only, SE(2) inside SE(3).

Why custom and not BetweenFactorPose3 with loose z/roll/pitch sigmas: the
Pose3 relative translation is expressed in the tilted body frame, so on a
slope its x/y parts depend on pitch and roll and the factor would leak
information into them. Here the error depends on the poses only through the
horizontal position of the sensor and the yaw of its x axis, so its
information has no component along altitude, roll or pitch (checked in
tests/test_sensors_more.py).

Also a ground vehicle's priors on one state: the soft plane of estimator.planar
(a known road height) and the vertical speed near zero (an unknown one).
"""

from __future__ import annotations

import gtsam
import numpy as np

from .heading import _skew, wrap_angle
from .custom import custom_factor


def _planar(pose: gtsam.Pose3, T_bs_R: np.ndarray, T_bs_t: np.ndarray, minus_skews):
    """Sensor (x, y), yaw of its x axis, and their 3x6 Jacobian w.r.t. the pose.
    `minus_skews`: -[x_s]x and -[t_bs]x, which a factor computes once (`_minus_skews`)."""
    xs = T_bs_R[:, 0]
    mx, mt = minus_skews
    R = pose.rotation().matrix()
    ps = pose.translation() + R @ T_bs_t
    c = R @ xs
    yaw = np.arctan2(c[1], c[0])
    n2 = max(c[0] ** 2 + c[1] ** 2, 1e-12)
    # filled in place: np.hstack per callback was a tenth of the callback's time
    dyaw = np.zeros(6)
    dyaw[:3] = np.array([-c[1], c[0], 0.0]) / n2 @ (R @ mx)
    Jxy = np.empty((2, 6))
    Jxy[:, :3] = (R @ mt)[:2]
    Jxy[:, 3:] = R[:2]
    return ps[:2], yaw, Jxy, dyaw


def _minus_skews(T_bs_R: np.ndarray, T_bs_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """-[x_s]x and -[t_bs]x of `_planar` (negation is exact: -(R S) = R (-S) to the bit)."""
    return -_skew(T_bs_R[:, 0]), -_skew(T_bs_t)


def planar_between_error(pose_i: gtsam.Pose3, pose_j: gtsam.Pose3, meas: np.ndarray,
                         R_bs: np.ndarray, t_bs: np.ndarray, jacobians=None, minus_skews=None) -> np.ndarray:
    """e = [Rot2(yaw_i)^T (xy_j - xy_i) - meas[:2], wrap(yaw_j - yaw_i - meas[2])]."""
    minus_skews = _minus_skews(R_bs, t_bs) if minus_skews is None else minus_skews
    xy_i, yaw_i, Jxy_i, dyaw_i = _planar(pose_i, R_bs, t_bs, minus_skews)
    xy_j, yaw_j, Jxy_j, dyaw_j = _planar(pose_j, R_bs, t_bs, minus_skews)
    c, s = np.cos(yaw_i), np.sin(yaw_i)
    C = np.array([[c, s], [-s, c]])
    dC = np.array([[-s, c], [-c, -s]])
    d = xy_j - xy_i
    e = np.empty(3)
    e[:2] = C @ d - meas[:2]
    e[2] = wrap_angle(yaw_j - yaw_i - meas[2])
    if jacobians is not None:
        Ji = np.zeros((3, 6))
        Ji[:2] = (dC @ d)[:, None] * dyaw_i - C @ Jxy_i
        Ji[2] = -dyaw_i
        Jj = np.zeros((3, 6))
        Jj[:2] = C @ Jxy_j
        Jj[2] = dyaw_j
        jacobians[0], jacobians[1] = Ji, Jj
    return e


def planar_between_factor(key_i: int, key_j: int, meas, noise, body_T_sensor: gtsam.Pose3 | None = None):
    meas = np.asarray(meas, float)
    T = body_T_sensor or gtsam.Pose3()
    R_bs, t_bs = T.rotation().matrix(), np.asarray(T.translation(), float)
    minus_skews = _minus_skews(R_bs, t_bs)   # constant: not rebuilt at every callback

    def err(this, values, jac):
        k = this.keys()
        return planar_between_error(values.atPose3(k[0]), values.atPose3(k[1]), meas, R_bs, t_bs, jac,
                                    minus_skews)

    return custom_factor(noise, [key_i, key_j], err)


def plane_error(pose: gtsam.Pose3, z0: float, jacobians=None) -> np.ndarray:
    """e = [n_x, n_y, z - z0]: the body z axis n = R e_z tilted out of the
    vertical, and the height off the plane; x, y and yaw are free, whatever
    the heading (a Pose3 prior with loose x, y and yaw sigmas couples yaw into
    the tilt through its chart). Right perturbation: dn/dw = -R [e_z]x,
    dz/dt = (R row 2)."""
    R = pose.rotation().matrix()
    e = np.array([R[0, 2], R[1, 2], pose.translation()[2] - z0])
    if jacobians is not None:
        dn = -R @ _skew(np.array([0.0, 0.0, 1.0]))
        J = np.zeros((3, 6))
        J[:2, :3] = dn[:2]
        J[2, 3:] = R[2]
        jacobians[0] = J
    return e


def plane_factor(pose_key: int, z0: float, z_sigma: float, tilt_sigma_rad: float):
    """The soft plane of estimator.planar on one state's pose (a Python factor:
    GTSAM's wheel has no attitude-only prior on a Pose3)."""
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([tilt_sigma_rad, tilt_sigma_rad, z_sigma]))

    def err(this, values, jac):
        return plane_error(values.atPose3(this.keys()[0]), z0, jac)
    return custom_factor(noise, [pose_key], err)


def vertical_speed_prior(vel_key: int, sigma_mps: float) -> gtsam.PriorFactorVector:
    """A ground vehicle's velocity along the navigation frame's up axis near
    zero: GTSAM's vector prior with zero precision on east and north, so it
    holds the vertical speed only."""
    noise = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, sigma_mps ** -2]))
    return gtsam.PriorFactorVector(vel_key, np.zeros(3), noise)
