"""The Gaussian-mixture (EM) position readings of noise/mixture.py."""

import gtsam
import numpy as np

from allsource.noise.mixture import UpdateMixture, gaussian_equivalent, refresh_all, responsibilities

L3 = np.eye(3) / 3.0  # 3 m peaks


def test_responsibilities_pick_the_peak_and_fall_back_to_null():
    means = np.array([[0.0, 0, 0], [100.0, 0, 0], [0, 150.0, 0]])
    prior = np.full(3, 0.95 / 3)
    w = responsibilities(np.array([1.0, -1.0, 0.5]), means, L3, prior, 0.05, 100.0)
    assert w[0] > 0.999 and w[1:].sum() < 1e-6
    # far from every peak: the no-peak hypothesis takes (almost) all the weight
    w = responsibilities(np.array([50.0, 70.0, 0.0]), means, L3, prior, 0.05, 100.0)
    assert w.sum() < 1e-6
    # without a null hypothesis the weights sum to one
    w = responsibilities(np.array([50.0, 70.0, 0.0]), means, L3, np.full(3, 1 / 3), 0.0, 100.0)
    assert abs(w.sum() - 1) < 1e-12


def test_the_m_step_is_one_gaussian():
    """sum_k w_k |p - mu_k|^2_S and W |p - m|^2_S differ by the same constant at every p."""
    rng = np.random.default_rng(2)
    means, w = rng.normal(0, 20, (6, 3)), rng.dirichlet(np.ones(6)) * 0.9
    S_inv = np.linalg.inv(np.diag([4.0, 9.0, 16.0]))
    W, m = gaussian_equivalent(w, means)
    assert abs(W - 0.9) < 1e-12
    gaps = [sum(wk * (p - mu) @ S_inv @ (p - mu) for wk, mu in zip(w, means)) - W * (p - m) @ S_inv @ (p - m)
            for p in rng.normal(0, 50, (5, 3))]
    np.testing.assert_allclose(gaps, gaps[0], rtol=1e-9)
    assert gaussian_equivalent(np.zeros(6), means) == (0.0, None)


def test_the_batched_e_step_is_the_single_one():
    rng = np.random.default_rng(3)
    mixes = [UpdateMixture(rng.normal(0, 30, (k, 3)), np.diag([9.0, 9.0, 25.0]), kind=kind)
             for k, kind in [(5, "sum"), (5, "sum"), (3, "sum"), (5, "max")]]
    P = np.array([m.means[0] for m in mixes]) + rng.normal(0, 2, (4, 3))   # near a peak: some weight
    one = [responsibilities(p, m.means, m.L, m.prior, m.null_weight, m.null_sigma, m.kind) for m, p in zip(mixes, P)]
    assert refresh_all(mixes, P) == [True] * 4
    for m, w in zip(mixes, one):
        np.testing.assert_allclose(m.weights, w, rtol=1e-12, atol=1e-300)
    assert refresh_all(mixes, P) == [False] * 4     # the same estimate: nothing to replace


def _solve(prior_mean, prior_sigma, peaks, init, steps: int = 30):
    """EM as the magnetometer runs it: the E-step at the estimate, then the
    M-step Gaussian (a GPSFactorArm) solved with the prior, until it settles."""
    mix = UpdateMixture(peaks, np.eye(3) * 9.0)
    p = np.asarray(init, float)
    for _ in range(steps):
        if not mix.take(responsibilities(p, mix.means, mix.L, mix.prior, mix.null_weight, mix.null_sigma),
                        tol_sigma=1e-6, tol_weight=1e-6):
            break
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose3(1, gtsam.Pose3(gtsam.Rot3(), prior_mean),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.01), prior_sigma])))
        if mix.center is not None:
            g.add(gtsam.GPSFactorArm(1, mix.center, np.zeros(3), gtsam.noiseModel.Gaussian.Covariance(mix.cov / mix.W)))
        v = gtsam.Values(); v.insert(1, gtsam.Pose3(gtsam.Rot3(), p))
        p = gtsam.LevenbergMarquardtOptimizer(g, v).optimize().atPose3(1).translation()
    return p, mix.weights


def test_em_converges_to_the_peak_consistent_with_the_prior():
    rng = np.random.default_rng(4)
    truth = np.array([30.0, -20.0, 1.0])
    peaks = truth + rng.uniform(-200, 200, (20, 3)) * [1, 1, 0.02]
    far = np.linalg.norm(peaks[:, :2] - truth[:2], axis=1) > 20
    peaks[~far, 0] += 40.0                                   # false peaks at least 20 m away
    peaks[7] = truth + [1.5, -1.0, 0.3]                      # the true peak
    prior_mean = truth + [8.0, 6.0, 0.0]                      # dead reckoning, 10 m off
    p, w = _solve(prior_mean, np.array([10.0, 10.0, 2.0]), peaks, prior_mean)
    assert np.argmax(w) == 7 and w[7] > 0.99
    # the answer is the prior-and-peak fusion: sigma 10 vs 3 horizontally
    k = 10.0 ** 2 / (10.0 ** 2 + 3.0 ** 2)
    expect_xy = prior_mean[:2] + k * (peaks[7][:2] - prior_mean[:2])
    np.testing.assert_allclose(p[:2], expect_xy, atol=0.05)  # measured within 1e-3 m
    assert np.linalg.norm(p - truth) < 3.0


def test_em_is_local_two_close_peaks():
    """Two peaks 30 m apart: EM settles on the one the other information
    supports, at the fusion of that peak (3 m) with the prior (5 m); started
    on the wrong side of the midpoint it stays with the nearer peak (local)."""
    peaks = np.array([[0.0, 0, 0], [30.0, 0, 0]])
    k = 5.0 ** 2 / (5.0 ** 2 + 3.0 ** 2)
    for prior_x, init_x, expect in ((3.0, 3.0, 0), (27.0, 27.0, 1), (12.0, 12.0, 0), (12.0, 24.0, 1)):
        p, w = _solve(np.array([prior_x, 0, 0]), np.array([5.0, 5.0, 5.0]), peaks, np.array([init_x, 0, 0]))
        assert np.argmax(w) == expect and w[expect] > 0.99, (prior_x, init_x, w)
        fused = prior_x + k * (peaks[expect][0] - prior_x)
        assert abs(p[0] - fused) < 0.05, (prior_x, init_x, p[0], fused)
