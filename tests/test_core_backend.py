"""The backends on their own: what they read out is the batch marginal of the
window they hold (its factors and the marginals of the states that left it),
and that equals the marginal of the whole problem at the same linearization
point."""

import gtsam
import numpy as np
import pytest

from allsource.core.backend import isam2_params, make_backend
from allsource.core.state_graph import relinearize_thresholds
from allsource.rig import EstimatorConfig

X = lambda i: gtsam.symbol("x", i)  # noqa: E731
N = 12


def _truth(i):
    """A turn of 3 degrees a step, 1 m forward, climbing 0.1 m."""
    return gtsam.Pose3(gtsam.Rot3.Yaw(np.radians(3 * i)),
                       np.array([np.cos(np.radians(3 * i)) * i, np.sin(np.radians(3 * i)) * i, 0.1 * i]))


def _factors(i):
    """The factors of step i, noise-free: a prior (i = 0) or the odometry from
    i - 1, and a loose position fix on every third."""
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.01), np.full(3, 0.1)])
    fs = []
    if i == 0:
        fs.append(gtsam.PriorFactorPose3(X(0), _truth(0), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    else:
        fs.append(gtsam.BetweenFactorPose3(X(i - 1), X(i), _truth(i - 1).between(_truth(i)), odo))
    if i % 3 == 0:
        fs.append(gtsam.GPSFactor(X(i), _truth(i).translation(), gtsam.noiseModel.Isotropic.Sigma(3, 2.0)))
    return fs


@pytest.fixture(params=["fixed_lag", "full"])
def run(request):
    cfg = EstimatorConfig().resolved(request.param)
    b = make_backend(request.param, isam2_params(cfg, relinearize_thresholds(cfg, ()), reuse_slots=True))
    everything = gtsam.NonlinearFactorGraph()
    for i in range(N):
        g = gtsam.NonlinearFactorGraph()
        for f in _factors(i):
            g.add(f)
            everything.add(f)
        v = gtsam.Values()
        v.insert(X(i), _truth(i))
        b.update(g, v, {X(i): float(i)}, [], cutoff=i - 4.0)   # states older than 4 s leave
    return request.param, b, everything


def _held(b):
    g = gtsam.NonlinearFactorGraph()
    fg = b.factors()
    for i in range(fg.size()):
        if fg.exists(i):
            g.add(fg.at(i))
    return g


def test_the_window_is_what_the_cutoff_leaves(run):
    kind, b, _ = run
    held = set(b.estimate().keys())
    assert held == ({X(i) for i in range(N - 5, N)} if kind == "fixed_lag" else {X(i) for i in range(N)})
    assert bool(b.marginal_factors()) == (kind == "fixed_lag")


def test_the_readout_is_the_batch_marginal_of_the_window(run):
    _, b, _ = run
    window = gtsam.Marginals(_held(b), b.linearization_point())
    for i in range(N - 5, N):
        np.testing.assert_allclose(b.marginal_covariance(X(i)), window.marginalCovariance(X(i)),
                                   rtol=1e-8, atol=1e-12)
    keys = [X(N - 2), X(N - 1)]
    np.testing.assert_allclose(b.joint_marginal_covariance(keys),
                               window.jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix(),
                               rtol=1e-8, atol=1e-12)


def test_the_window_marginal_is_the_whole_problem_marginal(run):
    """Noise-free data at the true poses: the marginalization point is the
    optimum, so folding the old states into a marginal loses nothing."""
    _, b, everything = run
    truth = gtsam.Values()
    for i in range(N):
        truth.insert(X(i), _truth(i))
    whole = gtsam.Marginals(everything, truth)
    for i in range(N - 5, N):
        assert b.estimate().atPose3(X(i)).equals(_truth(i), 1e-9)
        np.testing.assert_allclose(b.marginal_covariance(X(i)), whole.marginalCovariance(X(i)),
                                   rtol=1e-8, atol=1e-12)


def test_a_marginal_cholesky_cannot_take_is_read_by_qr(run):
    """The marginal is eliminated by Cholesky (cheap); where that fails, iSAM2's own
    marginalCovariance (the backend's factorization, QR by default) reads it."""
    _, b, _ = run
    qr = b._isam.marginalCovariance(X(N - 1))

    class NoCholesky:
        def __init__(self, isam):
            self._isam = isam

        def marginalFactor(self, key):
            raise RuntimeError("Indeterminant linear system detected")

        def __getattr__(self, name):
            return getattr(self._isam, name)

    b._isam = NoCholesky(b._isam)
    np.testing.assert_array_equal(b.marginal_covariance(X(N - 1)), qr)
