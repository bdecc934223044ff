"""Noise models a GTSAM factor cannot take itself, put around its whitened
error by a CustomFactor that returns the inner factor's whitened error and
Jacobians:

- `with_robust`: any robust loss, for a factor whose constructor only accepts
  a Gaussian noise model (e.g. OrientedPlane3Factor) and that cannot be
  cloned with a new one from Python (the robust model on unit sigmas, since
  the residual is already in sigmas);
- `with_mixture`: a Gaussian mixture on each row of the whitened residual
  (noise/scalar_mixture.py), for any sensor type (the rig's `mixture`)."""

from __future__ import annotations

import gtsam
import numpy as np
from ..noise.scalar_mixture import ScalarMixture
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


def key_dims(inner: gtsam.NonlinearFactor, values: gtsam.Values) -> list[int]:
    """The tangent dimension of each of the factor's keys, in its key order."""
    g = gtsam.GaussianFactorGraph()
    g.push_back(inner.linearize(values))
    grad = g.gradientAtZero()
    return [len(grad.at(k)) for k in inner.keys()]


def mixture_rows(w: np.ndarray, mix: ScalarMixture, g: np.ndarray | None = None):
    """The stacked mixture residual of the whitened errors w (predicted -
    measured, in sigmas) and each row's scale. Row i, component k:
    sqrt(g_ik) (w_i + mu_k) / s_k, where g_ik are the E-step weights of the
    residual e_i = -w_i (measured - predicted: a positive mean is a reading
    that came out long, as in the scalar mixtures). Component-major: rows
    k*d .. k*d + d - 1 are component k's."""
    if g is None:
        g = mix.row_weights(-w)
    sq = np.sqrt(g) / mix.sigma                       # (d, K)
    return (sq * (w[:, None] + mix.mu)).T.reshape(-1), sq


def with_mixture(inner: gtsam.NonlinearFactor, mix: ScalarMixture) -> gtsam.CustomFactor:
    """The mixture on each row of `inner`'s whitened residual (the inner
    factor's Gaussian noise model sets the unit). The E-step weights are
    taken at each linearization and held constant in the Jacobian (EM's
    M-step, as mixture_range.py); `mix` is shared, so a refit reaches every
    factor at its next linearization."""
    keys = list(inner.keys())
    d, K = inner.dim(), mix.k
    dims: list[int] = []

    def err(this, values, jac):
        if jac is None:
            return mixture_rows(np.asarray(inner.whitenedError(values), float), mix)[0]
        if not dims:
            dims.extend(key_dims(inner, values))
        parts = [None] * len(keys)
        w = whitened_error(inner, values, dims, parts)
        r, sq = mixture_rows(w, mix)
        for i, A in enumerate(parts):   # d(w_i)/dx scaled per component, component-major as the rows
            jac[i] = (sq.T[:, :, None] * A[None, :, :]).reshape(K * d, A.shape[1])
        return r

    return custom_factor(mix.noise_model(K * d), keys, err)
