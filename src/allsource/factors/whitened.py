"""Put any robust loss on a GTSAM factor whose constructor only accepts a
Gaussian noise model (e.g. OrientedPlane3Factor) and that cannot be cloned
with a new one from Python: a CustomFactor returns the inner factor's
whitened error and Jacobians, and carries the robust model (on unit sigmas,
since the residual is already in sigmas)."""

from __future__ import annotations

import gtsam
import numpy as np
from .custom import custom_factor


def whitened_error(inner: gtsam.NonlinearFactor, values: gtsam.Values, dims, jacobians=None) -> np.ndarray:
    lin = inner.linearize(values)
    A, b = lin.jacobian()  # A dx = b with b = -whitened error
    if jacobians is not None:
        c = 0
        for i, d in enumerate(dims):
            jacobians[i] = A[:, c:c + d]
            c += d
    return -np.asarray(b)


def with_robust(inner: gtsam.NonlinearFactor, dims, robust_unit_noise) -> gtsam.CustomFactor:
    """`robust_unit_noise`: a Robust model on a unit Gaussian of inner.dim()."""
    keys = list(inner.keys())

    def err(this, values, jac):
        return whitened_error(inner, values, dims, jac)

    return custom_factor(robust_unit_noise, keys, err)
