"""Drift-rate regression on known series."""

import numpy as np
import pytest

from allsource.selection.drift import fit_drift, three_sigma_bound


def test_fit_recovers_known_line():
    rng = np.random.default_rng(3)
    t = np.arange(100.0, 120.0, 1.0)
    b = 2.5 + 0.075 * (t - 100.0) + rng.normal(0, 0.01, t.size)
    fit = fit_drift(t, b)
    # noise 1 cm over 20 samples: slope error ~ 0.01/sqrt(20*33) ~ 4e-4 m/s
    assert fit.slope_mps == pytest.approx(0.075, abs=2e-3)
    assert fit.intercept_m == pytest.approx(2.5, abs=0.02)
    assert fit.predict(700.0) == pytest.approx(2.5 + 0.075 * 600, abs=1.5)
    assert fit.n == 20


def test_fit_exact_and_nonfinite_samples_dropped():
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    b = np.array([1.0, 1.5, np.nan, 2.5, 3.0])
    fit = fit_drift(t, b)
    assert fit.slope_mps == pytest.approx(0.5, abs=1e-12) and fit.n == 4


def test_fit_needs_two_times():
    with pytest.raises(ValueError, match="two distinct times"):
        fit_drift([1.0], [2.0])
    with pytest.raises(ValueError, match="two distinct times"):
        fit_drift([1.0, 1.0], [2.0, 3.0])


def test_three_sigma_bound():
    C = np.array([np.diag([1.0, 4.0, 4.0]), np.diag([0.0, 0.0, 0.0])])
    np.testing.assert_allclose(three_sigma_bound(C), [9.0, 0.0])
