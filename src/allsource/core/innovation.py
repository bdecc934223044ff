"""The innovation gate: one reading must not override the graph.

A reading whose factors touch only the pose and velocity of one state is
tested before it is added: its whitened residual r and Jacobian A at the
state's predicted value, with the state's covariance P (its marginal if
solved, else the motion model's prediction from the latest solved state),
give the chi-square r' (I + A P A')^-1 r. Beyond the gate the reading is
refused. Robust factors and those of plugins that say their factors are not
Gaussian (mixtures) are not gated: they bound their own influence.

The bound scales with the median chi-square of the sensor's recent readings
(see `bound`). Beyond it a reading is held, not refused, until the sensor's
next reading decides: refused if that one passes (the estimate was right and
it was the odd one), taken with it if that one fails too (two in a row: the
estimate is the likelier culprit), taken anyway after the hold time or before
its state leaves the window. A sensor slower than the hold time is not held
(nothing could decide in time). Beyond the far bound (100 sigma) a reading is
refused at once, unless `reopen` were refused in a row.
"""

from __future__ import annotations

import functools
import math

import gtsam
import numpy as np
from scipy import stats


HISTORY = 20   # readings of a sensor whose median chi-square scales its bound
MIN_HISTORY = 5


def bound(sigmas: float, dof: int, recent) -> float:
    """The gate's chi-square bound for a reading of `dof` dimensions: the
    n-sigma bound, scaled by the median chi-square per dof of the sensor's
    previous readings when that is above 1 (once there are MIN_HISTORY of
    them). An estimator that is overconfident for every reading of a sensor
    (an IMU noise set too low) is not something a single reading can be an
    outlier from: only a reading far out of line with the sensor's own recent
    innovations is."""
    scale = max(1.0, float(np.median(recent))) if len(recent) >= MIN_HISTORY else 1.0
    return threshold(sigmas, dof) * scale


@functools.lru_cache(maxsize=256)
def threshold(sigmas: float, dof: int) -> float:
    """Chi-square bound with the two-sided probability of `sigmas` in one dimension."""
    x = float(stats.chi2.isf(2 * stats.norm.sf(sigmas), dof))
    if math.isfinite(x):
        return x
    # beyond ~38 sigma the tail probability underflows: solve the tail's asymptotic form
    # log Q(d/2, x/2) ~ (d/2 - 1) log(x/2) - x/2 - log Gamma(d/2) for x
    target = math.log(2.0) + float(stats.norm.logsf(sigmas))
    x = sigmas * sigmas
    for _ in range(50):
        x = 2.0 * ((dof / 2 - 1) * math.log(x / 2) - math.lgamma(dof / 2) - target)
    return x


def gateable(factors, pose_key: int, vel_key: int) -> bool:
    keys = {k for f in factors for k in f.keys()}
    if not factors or not keys <= {pose_key, vel_key}:
        return False
    for f in factors:
        if not hasattr(f, "noiseModel"):
            return False
        if isinstance(f.noiseModel(), gtsam.noiseModel.Robust):
            return False
    return True


def chi_square(factors, values: gtsam.Values, P: np.ndarray, pose_key: int, vel_key: int) -> tuple[float, int]:
    """Summed over the factors of one reading (they share the state's P)."""
    cols = {pose_key: slice(0, 6), vel_key: slice(6, 9)}
    rows_A, rows_b = [], []
    for f in factors:
        j = f.linearize(values)
        A, b = j.jacobian()
        full = np.zeros((A.shape[0], 9))
        c = 0
        for k in j.keys():
            d = 6 if k == pose_key else 3
            full[:, cols[k]] = A[:, c:c + d]
            c += d
        rows_A.append(full)
        rows_b.append(b)
    A = np.vstack(rows_A)
    b = np.concatenate(rows_b)
    S = np.eye(len(b)) + A @ P @ A.T
    x = float(b @ np.linalg.solve(S, b))
    return (x if math.isfinite(x) else math.inf), len(b)
