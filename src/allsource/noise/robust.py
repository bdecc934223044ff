"""Robust losses: GTSAM m-estimators chosen by name in the rig file."""

from __future__ import annotations

import gtsam

_M = gtsam.noiseModel.mEstimator

# name -> constructor taking the threshold (in units of sigma)
_ESTIMATORS = {
    "huber": _M.Huber.Create,
    "cauchy": _M.Cauchy.Create,
    "tukey": _M.Tukey.Create,
    "dcs": _M.DCS.Create,
    "geman_mcclure": _M.GemanMcClure.Create,
    "welsch": _M.Welsch.Create,
    "fair": _M.Fair.Create,
    "truncated_ls": _M.TruncatedLeastSquares.Create,
}


def robust_names() -> list[str]:
    return sorted(_ESTIMATORS)


def apply_robust(base: gtsam.noiseModel.Base, robust) -> gtsam.noiseModel.Base:
    """Wrap `base` in the m-estimator described by `robust` (a rig RobustLoss or None)."""
    if robust is None:
        return base
    try:
        make = _ESTIMATORS[robust.kind]
    except KeyError:
        raise ValueError(f"unknown robust loss {robust.kind!r} (known: {', '.join(robust_names())})") from None
    return gtsam.noiseModel.Robust.Create(make(robust.threshold), base)
