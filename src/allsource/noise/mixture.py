"""Gaussian-mixture position readings, solved by EM (paper III-B.6).

A map-matching magnetometer reports up to 20 candidate positions (signal
peaks), at most one of them true. Each peak k is a Gaussian N(mu_k, S) on
the sensor position; a "none is true" hypothesis with weight `null_weight`
and a broad density (a Gaussian of sigma `null_sigma` evaluated at its
centre) absorbs readings that match no peak.

The E-step is the one every mixture of the project shares
(noise/scalar_mixture.py `posterior_weights`): `kind: max` keeps only the
most likely peak (a max-mixture). EM: at every periodic update the
responsibilities (the E-step at the current estimate)
    w_k = pi_k N(p; mu_k, S) / (pi_0 u_0 + sum_j pi_j N(p; mu_j, S))
are recomputed, and the M-step is the weighted least squares
    sum_k w_k |L (p - mu_k)|^2 = W |L (p - m)|^2 + const,   L^T L = S^-1,
one Gaussian N(m, S / W) with W = sum_k w_k, m = sum_k w_k mu_k / W, which
the graph holds as a built-in factor. Update after update the estimate moves
to the peak consistent with the other sensors.
"""

from __future__ import annotations

import numpy as np

from .scalar_mixture import posterior_weights


def responsibilities(p: np.ndarray, means: np.ndarray, L: np.ndarray, prior: np.ndarray,
                     null_weight: float, null_sigma: float, kind: str = "sum") -> np.ndarray:
    """Posterior weight of each peak at position p (the null hypothesis takes
    the rest); kind max: only the most likely peak (or none). Batched: p
    (..., 3), means (..., K, 3), prior (..., K) give weights (..., K)."""
    p, means = np.asarray(p, float), np.asarray(means, float)
    r = (means - p[..., None, :]) @ L.T          # (..., K, 3) whitened offsets
    logdet = np.sum(np.log(np.abs(np.diag(L))))  # log |S^-1/2|
    terms = -0.5 * np.sum(r ** 2, axis=-1) + logdet - 1.5 * np.log(2 * np.pi) + np.log(prior)
    if null_weight > 0:
        null = np.log(null_weight) - 3 * np.log(null_sigma) - 1.5 * np.log(2 * np.pi)
        terms = np.concatenate([terms, np.full(terms.shape[:-1] + (1,), null)], axis=-1)
    return posterior_weights(terms, kind)[..., :means.shape[-2]]


def gaussian_equivalent(weights: np.ndarray, means: np.ndarray) -> tuple[float, np.ndarray | None]:
    """The M-step's objective sum_k w_k |p - mu_k|^2_S is W |p - m|^2_S plus a
    constant, W = sum_k w_k and m = sum_k w_k mu_k / W: one Gaussian N(m, S / W).
    Returns (W, m); m is None when no peak has weight."""
    W = float(np.sum(weights))
    if W <= 1e-9:
        return 0.0, None
    return W, (weights @ means) / W


class UpdateMixture:
    """One mixture reading whose E-step runs once per periodic update (at the
    current estimate) and whose M-step is a built-in Gaussian factor: no
    Python callback inside iSAM2, which copies the whole linearization point
    on every call (Scenario 1's 10 Hz magnetometer: a third of an update).
    `take` says when the factor should be replaced; `refresh_all` runs the
    E-step of many readings at once."""

    def __init__(self, means, cov: np.ndarray, prior=None, null_weight: float = 0.05,
                 null_sigma: float = 100.0, kind: str = "sum"):
        self.means = np.asarray(means, float).reshape(-1, 3)
        K = len(self.means)
        if K == 0:
            raise ValueError("a mixture needs at least one component")
        self.cov = np.asarray(cov, float)
        self.L = np.linalg.inv(np.linalg.cholesky(self.cov))  # L^T L = S^-1
        p = np.full(K, 1.0 / K) if prior is None else np.asarray(prior, float)
        self.prior = (1.0 - null_weight) * p / p.sum()
        self.null_weight, self.null_sigma, self.kind = float(null_weight), float(null_sigma), kind
        self.weights = np.zeros(K)
        self.W, self.center = 0.0, None     # the Gaussian the graph holds now (W 0: none)

    def take(self, weights: np.ndarray, tol_sigma: float = 0.05, tol_weight: float = 0.05) -> bool:
        """New E-step weights. True when the held Gaussian should change: its
        weight by more than tol_weight (relative) or its centre by more than
        tol_sigma of its own sigma."""
        self.weights = weights
        W, m = gaussian_equivalent(weights, self.means)
        if m is None and self.center is None:
            return False
        if m is not None and self.center is not None:
            moved = np.linalg.norm(self.L @ (m - self.center)) * np.sqrt(max(W, self.W))
            if moved <= tol_sigma and abs(W - self.W) <= tol_weight * max(W, self.W):
                return False
        self.W, self.center = W, m
        return True


def refresh_all(mixes: list[UpdateMixture], positions: np.ndarray) -> list[bool]:
    """The E-step of many readings (each at its sensor position) and `take`: one
    batched computation per group of equal shape and noise (a 10 Hz magnetometer holds 100 in a window)."""
    groups: dict[tuple, list[int]] = {}
    for i, mx in enumerate(mixes):
        groups.setdefault((len(mx.means), mx.cov.tobytes(), mx.null_weight, mx.null_sigma, mx.kind), []).append(i)
    out = [False] * len(mixes)
    for idx in groups.values():
        m0 = mixes[idx[0]]
        w = responsibilities(positions[idx], np.stack([mixes[i].means for i in idx]), m0.L,
                             np.stack([mixes[i].prior for i in idx]), m0.null_weight, m0.null_sigma, m0.kind)
        for j, i in enumerate(idx):
            out[i] = mixes[i].take(w[j])
    return out
