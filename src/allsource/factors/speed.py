"""Forward speed in the sensor frame from pose and velocity: an odometer.
GTSAM has no such factor, so this is a CustomFactor."""

from __future__ import annotations

import gtsam
import numpy as np

from .heading import _skew
from .custom import custom_factor


def speed_error(pose: gtsam.Pose3, vel: np.ndarray, speed_meas: float, R_bs: np.ndarray,
                jacobians=None) -> np.ndarray:
    """e = x_s . (R^T v) - speed, with x_s the sensor's forward axis in the body.

    Lever-arm velocity (w x r) is neglected: it needs the angular rate, which
    is not a state. With R -> R Exp(w): d(R^T v) = [R^T v]x w.
    """
    R = pose.rotation().matrix()
    xs = R_bs[:, 0]
    vb = R.T @ vel
    e = xs @ vb - speed_meas
    if jacobians is not None:
        jacobians[0] = np.hstack([xs @ _skew(vb), np.zeros(3)]).reshape(1, 6)
        jacobians[1] = (xs @ R.T).reshape(1, 3)
    return np.array([float(e)])


def speed_factor(pose_key: int, vel_key: int, speed_meas: float, noise,
                 R_bs: np.ndarray | None = None) -> gtsam.CustomFactor:
    R_bs = np.eye(3) if R_bs is None else np.asarray(R_bs)

    def err(this, values, jac):
        k = this.keys()
        return speed_error(values.atPose3(k[0]), values.atVector(k[1]), speed_meas, R_bs, jac)

    return custom_factor(noise, [pose_key, vel_key], err)
