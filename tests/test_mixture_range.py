"""Ranges with a self-tuning Gaussian mixture (noise/scalar_mixture.py)."""

import gtsam
import numpy as np
import pytest

from allsource.factors.mixture_range import mixture_range_error
from allsource.noise.scalar_mixture import ScalarMixture
from conftest import numerical_jacobians


def test_mixture_range_jacobians_match_numerical_ones():
    mix = ScalarMixture(np.array([0.6, 0.4]), np.array([0.0, 2.0]), np.array([0.3, 1.5]))
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.1, 0.2), np.array([1.0, -2.0, 0.5]))
    b = np.array([10.0, 4.0, 1.0])
    arm = np.array([0.2, 0.1, 0.3])
    z = 13.0
    g = mix.weights(z - np.linalg.norm(pose.transformFrom(arm) - b))   # the E-step, held fixed
    J = [None, None]
    mixture_range_error(pose, b, z, arm, mix, J, g)
    num = numerical_jacobians(lambda p, q: mixture_range_error(p, q, z, arm, mix, None, g), [pose, b])
    np.testing.assert_allclose(J[0], num[0], atol=1e-6)
    np.testing.assert_allclose(J[1], num[1], atol=1e-6)


@pytest.mark.parametrize("kind", ["sum", "max"])
def test_weights_are_responsibilities_or_the_best_component(kind):
    mix = ScalarMixture(np.array([0.5, 0.5]), np.array([0.0, 5.0]), np.array([1.0, 1.0]), kind)
    assert mix.weights(0.0)[0] > 0.99 and mix.weights(5.0)[1] > 0.99
    w = mix.weights(2.5)
    assert (np.allclose(w, [0.5, 0.5]) if kind == "sum" else sorted(w) == [0.0, 1.0])


def test_em_recovers_a_biased_component():
    # line-of-sight ranges (sigma 0.2 m) and 30 % arriving the long way (+4 m, sigma 1.5 m)
    rng = np.random.default_rng(0)
    e = np.r_[rng.normal(0.0, 0.2, 7000), rng.normal(4.0, 1.5, 3000)]
    start = ScalarMixture(np.array([0.7, 0.3]), np.array([0.0, 1.0]), np.array([0.3, 3.0]))
    fit = start.fit(e, iterations=100)
    i = int(np.argmax(fit.mu))
    assert fit.w[i] == pytest.approx(0.3, abs=0.02) and fit.mu[i] == pytest.approx(4.0, abs=0.15)
    assert fit.sigma[i] == pytest.approx(1.5, abs=0.1) and fit.sigma[1 - i] == pytest.approx(0.2, abs=0.02)


def test_em_fits_a_cauchy_nlos_component_where_a_gaussian_one_blows_up():
    # 30 % of the ranges with a Cauchy error (+4 m, scale 1.5 m): the Gaussian mixture's wide
    # component widens to tens of metres to take the tail; a Cauchy one finds the scale
    rng = np.random.default_rng(0)
    e = np.r_[rng.normal(0.0, 0.2, 7000), 4.0 + 1.5 * rng.standard_cauchy(3000)]
    start = dict(w=np.array([0.7, 0.3]), mu=np.array([0.0, 1.0]), sigma=np.array([0.3, 3.0]))
    heavy = ScalarMixture(**start, cauchy=np.array([False, True])).fit(e, iterations=100)
    assert heavy.w[1] == pytest.approx(0.3, abs=0.02) and heavy.mu[1] == pytest.approx(4.0, abs=0.15)
    assert heavy.sigma[1] == pytest.approx(1.5, abs=0.1) and heavy.sigma[0] == pytest.approx(0.2, abs=0.02)
    assert ScalarMixture(**start).fit(e, iterations=100).sigma[1] > 20.0


def test_cauchy_component_density_and_row_weights():
    from scipy import stats
    mix = ScalarMixture(np.array([0.6, 0.4]), np.array([0.0, 3.0]), np.array([1.0, 2.0]),
                        cauchy=np.array([False, True]))
    e = np.array([-1.0, 0.5, 3.0, 40.0])
    np.testing.assert_allclose(mix.log_densities(e), np.column_stack([
        np.log(0.6) + stats.norm.logpdf(e, 0.0, 1.0), np.log(0.4) + stats.cauchy.logpdf(e, 3.0, 2.0)]), rtol=1e-12)
    g = np.array([mix.weights(x) for x in e])
    d = (e - 3.0) / 2.0
    np.testing.assert_allclose(mix.row_weights(e), g * np.column_stack([np.ones(4), 2.0 / (1.0 + d * d)]))
    plain = ScalarMixture(mix.w, mix.mu, mix.sigma)          # all Gaussian: the responsibilities
    np.testing.assert_array_equal(plain.row_weights(e), np.array([plain.weights(x) for x in e]))


@pytest.mark.slow
@pytest.mark.needs_data("librsf_ranging_m3500/M3500_skewed_Input.txt")
def test_m3500_skewed_ranges_with_the_adaptive_mixture(shared_data):
    """The skewed set's first 600 s: the mixture fitted to the run's own residuals finds
    the biased component (mean about +5.8 m, half the ranges) and beats the Cauchy loss,
    which cannot take a one-sided error (measured 0.261 m against 0.342 m online)."""
    from allsource.estimator import Estimator
    from allsource.datasets.librsf import load_m3500
    from allsource.evaluation.metrics import Reference, error_stats

    def run(ds):
        est = Estimator(ds.rig)
        est.run(ds.measurements)
        sols = [s for s in est.solutions if s is not None]
        return est, error_stats([s.t for s in sols], [s.pose.translation() for s in sols],
                                Reference(ds.truth.t, ds.truth.p)).horizontal_rms_m
    folder = shared_data / "librsf_ranging_m3500"
    _, cauchy = run(load_m3500("skewed", folder, robust="cauchy", duration_s=600))
    ds = load_m3500("skewed", folder, duration_s=600)
    ds.rig = ds.rig.model_copy(update={"sensors": [s.model_copy(update={"params": {"mixture": {}}})
                                                   if s.id == "ranges" else s for s in ds.rig.sensors]})
    est, mixed = run(ds)
    p = est.plugins["ranges"]
    assert p.refits >= 20
    assert p.mixture.mu.max() > 3.0 and p.mixture.w[int(np.argmax(p.mixture.mu))] > 0.3
    assert mixed < 0.35 and mixed < 0.8 * cauchy, (mixed, cauchy)


class _Window:
    """A smoother's window as the mixture sees it: states 0..n, those below `edge` marginalized."""

    def __init__(self):
        self.edge, self.shift = 0, 0.0

    def in_window(self, s):
        return s >= self.edge

    def estimate(self, s):
        return (self.shift,) if self.in_window(s) else None


def test_window_source_refits_on_the_window_at_the_current_estimate():
    """libRSF's way (source window): the readings in the window re-evaluated at each refit,
    those that left it at their last value; stream takes each residual once."""
    from allsource.noise.scalar_mixture import make_mixture
    rng = np.random.default_rng(5)
    e = np.where(rng.random(400) < 0.25, rng.normal(4.0, 1.0, 400), rng.normal(0.0, 1.0, 400))
    mixes = {src: make_mixture({"source": src, "window": 200, "every": 50,
                                "components": [(0.7, 0.0, 1.0), (0.3, 1.0, 3.0)]}) for src in ("stream", "window")}
    ctx = _Window()
    for k in range(400):                         # one reading per state; the smoother keeps 50 states
        for m in mixes.values():
            m.hold(k, float(e[k]))
        ctx.edge = max(k - 49, 0)
        for m in mixes.values():
            m.learn(ctx, lambda est, r: r - est[0])
    win, stream = mixes["window"], mixes["stream"]
    assert len(win.live) == 50 and len(win.residuals) == 200 and win.refits == stream.refits == 7
    for m in (win, stream):                      # both find the NLOS component: 25 % at +4
        assert abs(m.mixture.w[1] - 0.25) < 0.08 and abs(m.mixture.mu[1] - 4.0) < 0.5
    ctx.shift = 1.0                              # the estimate moves: only the window's residuals follow
    win.since_fit = stream.since_fit = 50
    win.learn(ctx, lambda est, r: r - est[0])
    np.testing.assert_allclose(win._fit_input()[-50:], e[-50:] - 1.0)
    np.testing.assert_allclose(win._fit_input()[:150], e[200:350])
    np.testing.assert_allclose(stream._fit_input(), e[-200:])


def test_the_rigs_generic_mixture_takes_no_window_source():
    from allsource.core.noise_mixtures import NoiseMixtures
    with pytest.raises(ValueError, match="source 'window' is for a ranging or pseudo-range"):
        NoiseMixtures().add("gps", {"source": "window"})
