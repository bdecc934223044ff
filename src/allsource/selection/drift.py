"""Predicted drift rate (paper IV-B.2, Fig. 5): a straight line fitted by
least squares to the 3-sigma position bound over the window; its slope is the
drift rate (m/s), its value at time T the predicted error bound at T."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DriftFit:
    slope_mps: float
    intercept_m: float      # bound at t0
    t0: float
    n: int

    def predict(self, t: float) -> float:
        return self.intercept_m + self.slope_mps * (t - self.t0)


def three_sigma_bound(position_covs) -> np.ndarray:
    """3 sqrt(trace P): the 3-sigma bound of the 3D position error."""
    C = np.asarray(position_covs, float)
    return 3.0 * np.sqrt(np.clip(np.einsum("nii->n", C), 0.0, None))


def fit_drift(t, bound) -> DriftFit:
    t = np.asarray(t, float)
    b = np.asarray(bound, float)
    ok = np.isfinite(t) & np.isfinite(b)
    t, b = t[ok], b[ok]
    if len(t) < 2 or np.ptp(t) <= 0:
        raise ValueError(f"drift fit needs at least two distinct times, got {len(t)} samples")
    t0 = float(t[0])
    slope, icpt = np.polyfit(t - t0, b, 1)
    return DriftFit(float(slope), float(icpt), t0, len(t))
