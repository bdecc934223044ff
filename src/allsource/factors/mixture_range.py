"""Range to a beacon with a scalar Gaussian-mixture noise (noise/scalar_mixture.py).

Keys: the pose and the beacon (a Point3 variable, as GTSAM's RangeFactor3D).
e = z - |p_s - b|, p_s = p + R arm; the residual is the mixture's stacked
[sqrt(g_k) (e - mu_k) / s_k] (one row per component, the row weights g_k
held constant in the Jacobian). The mixture object is shared: when the sensor refits it, every
factor uses the new components at its next linearization."""

from __future__ import annotations

import gtsam
import numpy as np

from ..noise.scalar_mixture import ScalarMixture
from .custom import custom_factor
from .gnss import antenna_position


def mixture_range_error(pose: gtsam.Pose3, b: np.ndarray, z: float, arm: np.ndarray, mix: ScalarMixture,
                        jacobians=None, g=None) -> np.ndarray:
    pa, Jp = antenna_position(pose, arm)
    d = pa - np.asarray(b, float)
    r = float(np.linalg.norm(d))
    e = z - r
    g = mix.row_weights(e)[0] if g is None else g
    sq = np.sqrt(g) / mix.sigma
    res = -sq * (e - mix.mu)          # = sq (r - z + mu): increases with the predicted range
    if jacobians is not None:
        u = d / max(r, 1e-9)
        jacobians[0] = np.outer(sq, u @ Jp)
        jacobians[1] = np.outer(sq, -u)
    return res


def mixture_range_factor(pose_key: int, beacon_key: int, z: float, arm: np.ndarray, mix: ScalarMixture):
    def err(this, values, jacobians):
        return mixture_range_error(values.atPose3(pose_key), values.atPoint3(beacon_key), z, arm, mix, jacobians)
    return custom_factor(mix.noise_model(mix.k), [pose_key, beacon_key], err)
