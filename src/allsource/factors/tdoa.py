"""Time difference of arrival from a beacon pair at known positions, as a
range difference (c * TDOA, metres). GTSAM has no TDOA factor, so this is a
CustomFactor on the pose."""

from __future__ import annotations

import gtsam
import numpy as np

from .gnss import antenna_position
from .custom import custom_factor


def tdoa_error(pose: gtsam.Pose3, b1: np.ndarray, b2: np.ndarray, meas: float, arm: np.ndarray,
               jacobians=None) -> np.ndarray:
    """e = |b1 - pa| - |b2 - pa| - meas, with pa = p + R arm the receiver position."""
    pa, Jp = antenna_position(pose, arm)
    d1, d2 = b1 - pa, b2 - pa
    r1, r2 = np.linalg.norm(d1), np.linalg.norm(d2)
    e = r1 - r2 - meas
    if jacobians is not None:
        jacobians[0] = ((-d1 / max(r1, 1e-9) + d2 / max(r2, 1e-9)) @ Jp).reshape(1, 6)
    return np.array([e])


def tdoa_factor(pose_key: int, b1, b2, meas: float, arm, noise) -> gtsam.CustomFactor:
    b1, b2, arm = (np.asarray(x, float) for x in (b1, b2, arm))

    def err(this, values, jac):
        return tdoa_error(values.atPose3(this.keys()[0]), b1, b2, meas, arm, jac)

    return custom_factor(noise, [pose_key], err)
