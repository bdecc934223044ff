"""The rig's `mixture` on any sensor type (core/noise_mixtures.py,
factors/whitened.py `with_mixture`): the wrapper's Jacobians, a skewed error
that the Gaussian, a robust loss and the mixture meet, clean data, and the
rig's errors.

Measured on these seeds (IMU + GPS, 300 s, 20 % of the fixes pushed up by
5-20 m, sigma 2 m): 3D RMS Gaussian (default gate) 3.27 / 2.54 / 2.46 m,
Cauchy 1.84 / 1.63 / 1.64, adaptive mixture 1.50 / 1.45 / 1.34; on clean
data 1.36 / 1.32 / 1.29 Gaussian against 1.39 / 1.34 / 1.28 with the
mixture (seeds 11 / 12 / 13)."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from aiding_scenarios import rms, run, scenario
from conftest import numerical_jacobians
from allsource.estimator import Estimator
from allsource.factors.whitened import mixture_rows, with_mixture
from allsource.noise.scalar_mixture import ScalarMixture
from allsource.rig import RigError
from allsource.sim.scenario import simulate

X, H = gtsam.symbol("x", 0), gtsam.symbol("h", 0)
POSE = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.1, 0.2), np.array([1.0, 2.0, 3.0]))


def _values(pose, h=None):
    v = gtsam.Values()
    v.insert(X, pose)
    if h is not None:
        v.insert(H, float(h))
    return v


@pytest.mark.parametrize("kind", ["sum", "max"])
def test_with_mixture_jacobians_match_central_differences(kind):
    """Two factor shapes (GPSFactorArm: one Pose3 key, 3 rows; BarometricFactor:
    Pose3 + a scalar bias, 1 row). The E-step weights are held constant in the
    Jacobian (EM's M-step), so the reference differentiates the residual with
    the weights of the linearization point."""
    mix = ScalarMixture(np.array([0.7, 0.3]), np.array([0.0, 2.0]), np.array([1.0, 4.0]), kind)
    gps = gtsam.GPSFactorArm(X, np.array([1.8, 1.1, 5.5]), np.array([0.4, -0.2, 1.1]),
                             gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0, 1.5, 2.0])))
    baro = gtsam.BarometricFactor(X, H, 101.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.5))
    for inner, args in ((gps, [POSE]), (baro, [POSE, 0.3])):
        v = _values(*args)
        w0 = np.asarray(inner.whitenedError(v))
        from allsource.noise.scalar_mixture import posterior_weights
        g0 = posterior_weights(mix.log_densities(-w0), kind)
        f = with_mixture(inner, mix)
        r = f.unwhitenedError(v)
        assert np.allclose(r, mixture_rows(w0, mix, g0)[0])
        assert r.shape == (inner.dim() * mix.k,)
        lin = f.linearize(v)
        A, _ = lin.jacobian()
        Hn = numerical_jacobians(lambda *a: mixture_rows(np.asarray(inner.whitenedError(_values(*a))), mix, g0)[0],
                                 args)
        assert np.allclose(A, np.hstack(Hn), atol=1e-6), (A, np.hstack(Hn))
        # a sum-mixture of one Gaussian is the inner factor itself
        one = with_mixture(inner, ScalarMixture(np.array([1.0]), np.array([0.0]), np.array([1.0]), kind))
        assert np.allclose(one.unwhitenedError(v), w0)
        assert np.allclose(one.linearize(v).jacobian()[0], inner.linearize(v).jacobian()[0])


GPS = {"id": "gps", "type": "gps", "rate_hz": 1, "noise": {"sigma_h": 2.0, "sigma_v": 2.0}}


def _pushed_up(res, seed, rate=0.2, lo=5.0, hi=20.0):
    """A skewed error: that share of the fixes pushed up by lo-hi m (a
    reflected signal: a symmetric robust loss cannot remove its bias)."""
    rng = np.random.default_rng(seed + 100)
    out = []
    for m in res.measurements:
        if m.sensor_id == "gps" and rng.random() < rate:
            v = np.array(m.value, float)
            v[2] += rng.uniform(lo, hi)
            m = dataclasses.replace(m, value=v)
        out.append(m)
    return out


@pytest.mark.slow
def test_adaptive_mixture_on_gps_beats_gaussian_and_cauchy_on_skewed_errors():
    seed, dur = 11, 300.0
    res = {k: simulate(scenario([{**GPS, **extra}], duration_s=dur, seed=seed))
           for k, extra in (("gaussian", {}), ("cauchy", {"robust": {"kind": "cauchy", "threshold": 2.3849}}),
                            ("mixture", {"mixture": True}))}
    err = {}
    for k, r in res.items():
        est, e = run(r, ["imu", "gps"], _pushed_up(r, seed))
        err[k] = e["pos"]
        if k == "mixture":
            mx = est.noise_mixtures.summary()["gps"]
    three_d = {k: rms(e) for k, e in err.items()}
    up = {k: rms(e[:, 2]) for k, e in err.items()}
    # measured 3D 3.27 / 1.84 / 1.50 m, vertical 3.04 / 1.32 / 0.90 m
    assert three_d["mixture"] <= 0.6 * three_d["gaussian"], three_d
    assert three_d["mixture"] <= 0.9 * three_d["cauchy"], three_d
    assert up["mixture"] <= 0.75 * up["cauchy"], up
    # the refits found the biased component: about a third of the up rows' 20 % (6.7 % of all
    # rows), its mean several sigmas long (measured weight 0.064, mean 7.5 sigma, 7 refits)
    assert mx["refits"] >= 3
    assert 0.03 <= mx["weights"][1] <= 0.12 and mx["means"][1] >= 4.0, mx
    assert mx["means"][0] == 0.0 and mx["sigmas"][0] >= 1.0   # the unbiased core at the stated sigma


@pytest.mark.slow
def test_mixture_costs_nothing_on_clean_data():
    seed, dur = 11, 300.0
    plain = rms(run(simulate(scenario([GPS], duration_s=dur, seed=seed)), ["imu", "gps"])[1]["pos"])
    mixed = rms(run(simulate(scenario([{**GPS, "mixture": True}], duration_s=dur, seed=seed)),
                    ["imu", "gps"])[1]["pos"])
    assert mixed <= 1.05 * plain, (plain, mixed)   # measured 1.389 against 1.363 m


def test_mixture_rig_errors_name_the_sensor():
    with pytest.raises((RigError, ValueError), match="choose one"):
        scenario([{**GPS, "mixture": True, "robust": {"kind": "cauchy"}}], duration_s=10.0)
    with pytest.raises((RigError, ValueError), match="components"):
        scenario([{**GPS, "mixture": {"components": [[0.5, 0.0, -1.0]]}}], duration_s=10.0)
    rng = {"id": "uwb", "type": "ranging", "rate_hz": 1, "noise": {"sigma_m": 0.5}, "mixture": True}
    res = simulate(scenario([GPS], duration_s=10.0))
    rig = res.rig.model_copy(update={"sensors": [*res.rig.sensors, type(res.rig.sensors[0]).model_validate(rng)]})
    with pytest.raises(ValueError, match="'uwb'.*params.mixture"):
        Estimator(rig)
