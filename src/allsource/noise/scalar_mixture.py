"""Gaussian mixtures on a scalar residual, fitted by EM to the sensor's own
residuals (libRSF's self-tuning mixtures, for ranges through walls and
non-line-of-sight signals).

A component k has a weight w_k, a mean mu_k and a sigma s_k on the residual
e = measured - predicted; a component with a positive mean is a biased one
(a range that came the long way). Two ways to use it in least squares:

- `sum` (EM, the default): at each linearization the responsibilities
  g_k = w_k N(e; mu_k, s_k) / sum_j w_j N(e; mu_j, s_j) are computed and the
  residual is the stacked [sqrt(g_k) (e - mu_k) / s_k]_k, the weights held
  constant in the Jacobian: the M-step of EM;
- `max` (Olson and Agarwal's max-mixture): only the most likely component.

`fit` is a 1-D EM over a window of residuals; the sensor refits as the run
goes, so the components follow the data (docs/sensors.md, ranging).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

_LOG2PI = np.log(2 * np.pi)


@dataclass
class ScalarMixture:
    w: np.ndarray
    mu: np.ndarray
    sigma: np.ndarray
    kind: Literal["sum", "max"] = "sum"

    @property
    def k(self) -> int:
        return len(self.w)

    def log_densities(self, e) -> np.ndarray:
        """(N, K) log w_k N(e; mu_k, s_k)."""
        e = np.atleast_1d(np.asarray(e, float))[:, None]
        z = (e - self.mu) / self.sigma
        return np.log(self.w) - 0.5 * z * z - np.log(self.sigma) - 0.5 * _LOG2PI

    def weights(self, e: float) -> np.ndarray:
        """Responsibilities (sum) or the one-hot most likely component (max) at e."""
        lg = self.log_densities(e)[0]
        if self.kind == "max":
            out = np.zeros(self.k)
            out[int(np.argmax(lg))] = 1.0
            return out
        g = np.exp(lg - lg.max())
        return g / g.sum()

    def fit(self, e, iterations: int = 30, min_sigma: float = 1e-3) -> "ScalarMixture":
        """EM from this mixture as the start; returns the refitted one (same kind)."""
        e = np.asarray(e, float)
        w, mu, s = self.w.copy(), self.mu.copy(), self.sigma.copy()
        for _ in range(iterations):
            m = ScalarMixture(w, mu, s)
            lg = m.log_densities(e)
            g = np.exp(lg - lg.max(axis=1, keepdims=True))
            g /= g.sum(axis=1, keepdims=True)
            n = g.sum(axis=0) + 1e-12
            w = n / n.sum()
            mu = (g * e[:, None]).sum(axis=0) / n
            s = np.sqrt(np.maximum((g * (e[:, None] - mu) ** 2).sum(axis=0) / n, min_sigma ** 2))
        return ScalarMixture(np.maximum(w, 1e-6) / np.maximum(w, 1e-6).sum(), mu, s, self.kind)
