"""Yaw (heading) of a pose: a compass reading. No GTSAM factor measures yaw
alone (MagFactor needs a field model and a bias), so this is a CustomFactor."""

from __future__ import annotations

import gtsam
import numpy as np
from .custom import custom_factor


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def yaw_error(pose: gtsam.Pose3, yaw_meas: float, R_bs: np.ndarray, jacobians=None,
              minus_skew: np.ndarray | None = None) -> np.ndarray:
    """e = yaw(R_nb R_bs) - yaw_meas, wrapped to (-pi, pi].

    yaw is atan2 of the sensor x axis in the navigation frame (ENU: from east,
    counter-clockwise). Right perturbation R Exp(w) moves the sensor x axis c
    by dc = -R [R_bs e1]x w. `minus_skew`: -[R_bs e1]x, which a factor computes once.
    """
    R = pose.rotation().matrix()
    xs = R_bs[:, 0]
    c = R @ xs
    e = wrap_angle(np.arctan2(c[1], c[0]) - yaw_meas)
    if jacobians is not None:
        n2 = c[0] ** 2 + c[1] ** 2
        dyaw_dc = np.array([-c[1], c[0], 0.0]) / max(n2, 1e-12)
        # -(R S) = R (-S) to the bit; filled in place, without np.hstack at every callback
        dc_dw = R @ (-_skew(xs) if minus_skew is None else minus_skew)
        J = np.zeros((1, 6))
        J[0, :3] = dyaw_dc @ dc_dw
        jacobians[0] = J
    return np.array([float(e)])


def yaw_factor(pose_key: int, yaw_meas: float, noise, R_bs: np.ndarray | None = None) -> gtsam.CustomFactor:
    R_bs = np.eye(3) if R_bs is None else np.asarray(R_bs)
    minus_skew = -_skew(R_bs[:, 0])

    def err(this, values, jac):
        return yaw_error(values.atPose3(this.keys()[0]), yaw_meas, R_bs, jac, minus_skew)

    return custom_factor(noise, [pose_key], err)
