"""The backends on their own: what they read out is the batch marginal of the
window they hold (its factors and the marginals of the states that left it),
and that equals the marginal of the whole problem at the same linearization
point."""

import gtsam
import numpy as np
import pytest

from allsource.core.backend import isam2_params, make_backend
from allsource.core.state_graph import relinearize_threshold_vectors, relinearize_thresholds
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


def _backend(kind: str, cfg=None, stale=None):
    """A backend by kind: full, fixed_lag (GTSAM's smoother), or states_last (the fixed lag
    in its own order)."""
    smoother = "full" if kind == "full" else "fixed_lag"
    cfg = cfg or EstimatorConfig().resolved(smoother)
    return make_backend(smoother, isam2_params(cfg, relinearize_thresholds(cfg, ()), reuse_slots=True),
                        stale, None, "states_last" if kind == "states_last" else "smoother")


@pytest.fixture(params=["fixed_lag", "full", "states_last"])
def run(request):
    b = _backend(request.param)
    everything = gtsam.NonlinearFactorGraph()
    for i in range(N):
        g = gtsam.NonlinearFactorGraph()
        for f in _factors(i):
            g.add(f)
            everything.add(f)
        v = gtsam.Values()
        v.insert(X(i), _truth(i))
        b.update(g, v, {X(i): float(i)}, [], cutoff=i - 4.0, last=(X(i),))   # states older than 4 s leave
    return ("full" if request.param == "full" else "fixed_lag"), b, everything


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


# ------------------------------------------------------------------ refresh of frozen variables
L = lambda i: gtsam.symbol("l", i)  # noqa: E731


def _drifting(stale: bool, turn: bool, order: str = "smoother"):
    """A chain whose position fixes pull the window 0.1 m a step along y once it
    has left states behind, so that the variable next to the marginal (frozen)
    moves away from where it was linearized. `turn`: the turning chain of poses
    (a nonlinear problem), else a straight chain of points (linear)."""
    cfg = EstimatorConfig().resolved("fixed_lag")
    th = relinearize_threshold_vectors(cfg, ())
    b = make_backend("fixed_lag", isam2_params(cfg, relinearize_thresholds(cfg, ()), reuse_slots=True),
                     th if stale else None, None, order)
    stale_seen, refreshed = [], 0
    for i in range(N):
        pull = np.array([0.0, 0.1 * max(i - 5, 0), 0.0])
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if turn:
            if i == 0:
                g.add(gtsam.PriorFactorPose3(X(0), _truth(0), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
            else:
                g.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), _truth(i - 1).between(_truth(i)),
                                               gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.01),
                                                                                     np.full(3, 0.1)])))
            g.add(gtsam.GPSFactor(X(i), _truth(i).translation() + pull, gtsam.noiseModel.Isotropic.Sigma(3, 0.5)))
            v.insert(X(i), _truth(i))
            key = X(i)
        else:
            step = np.array([1.0, 0.0, 0.0])
            if i == 0:
                g.add(gtsam.PriorFactorPoint3(L(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
            else:
                g.add(gtsam.BetweenFactorPoint3(L(i - 1), L(i), step, gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
            g.add(gtsam.PriorFactorPoint3(L(i), i * step + pull, gtsam.noiseModel.Isotropic.Sigma(3, 0.5)))
            v.insert(L(i), i * step)
            key = L(i)
        b.update(g, v, {key: float(i)}, [], cutoff=i - 4.0, last=(key,))
        fg = b.factors()
        held = [s for s in range(fg.size()) if fg.exists(s)]
        moved = b.refresh()
        if moved is not None:
            refreshed += 1
            # every factor held before, marginals included, has its slot in the new backend
            fg = b.factors()
            assert sorted(moved) == held
            assert sorted(moved.values()) == [s for s in range(fg.size()) if fg.exists(s)]
            assert b.frozen() == set()
        delta = b._isam.getDelta()
        stale_seen.append(max((np.max(np.abs(delta.at(k)) / th[chr(gtsam.Symbol(k).chr())])
                               for k in b.frozen()), default=0.0))
    return b, refreshed, stale_seen


def test_a_refreshed_window_holds_no_stale_frozen_variable():
    """With the stale thresholds, each update that leaves a frozen state more
    than its relinearization threshold from its linearization point starts the
    window afresh, so after every update none is; without them the frozen
    state of this chain ends up to 2.4 times its threshold away (measured)."""
    _, refreshed, stale = _drifting(True, turn=True)
    assert refreshed >= 3, refreshed
    assert max(stale) <= 1.0, stale
    _, refreshed, stale = _drifting(False, turn=True)
    assert refreshed == 0
    assert max(stale) > 2.0, stale


@pytest.mark.parametrize("order", ["smoother", "states_last"])
def test_a_refresh_keeps_the_marginal_where_it_was_made(order):
    """The marginal factors are read at their own linearization point after a
    refresh (anchored there, their b shifted to the new point): on a linear
    problem the refreshed window gives the estimate of the one that never
    refreshes, in either elimination order. Read at the new point as they are, the
    marginals would move the window by the drift of the frozen variable (measured:
    5.6 cm here)."""
    fresh, refreshed, _ = _drifting(True, turn=False, order=order)
    kept, _, _ = _drifting(False, turn=False, order=order)
    assert refreshed >= 1, refreshed
    a, b = fresh.estimate(), kept.estimate()
    assert set(a.keys()) == set(b.keys())
    for k in a.keys():
        np.testing.assert_allclose(a.atPoint3(k), b.atPoint3(k), atol=1e-6)


def test_a_refresh_that_cannot_be_solved_keeps_the_window():
    """A new window that fails to solve raises, and the backend goes on with
    the one it had (frozen, with its factors and estimate)."""
    b, _, _ = _drifting(True, turn=False)
    before = b.estimate()
    n = sum(b.factors().exists(s) for s in range(b.factors().size()))
    b._drifted = lambda: True
    real = b.update

    def failing(*a, **k):
        raise RuntimeError("indeterminant system")
    b.update = failing
    with pytest.raises(RuntimeError):
        b.refresh()
    b.update = real
    assert sum(b.factors().exists(s) for s in range(b.factors().size())) == n
    after = b.estimate()
    for k in before.keys():
        np.testing.assert_allclose(after.atPoint3(k), before.atPoint3(k), atol=1e-12)
    assert b.refresh() is not None   # and it still refreshes once the update solves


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


@pytest.mark.parametrize("skip", [1, 2])
def test_the_next_linearization_point_is_where_isam2_linearizes(skip):
    """The fixed lag reads an anchored marginal again where the next update will
    linearize its variables (FixedLagBackend._next_linearization_point): iSAM2's own
    linearization point after that update, some variables moved past their threshold
    and others not, at every relinearizeSkip-th update only."""
    cfg = EstimatorConfig().resolved("fixed_lag").model_copy(update={"relinearize_skip": skip})
    b = make_backend("fixed_lag", isam2_params(cfg, relinearize_thresholds(cfg, ()), reuse_slots=True),
                     relinearize_threshold_vectors(cfg, ()))
    rng = np.random.default_rng(2)
    moved = 0
    for i in range(N):
        g = gtsam.NonlinearFactorGraph()
        for f in _factors(i):
            g.add(f)
        v = gtsam.Values()
        # started off the truth, some by more than the thresholds, so that some relinearize
        v.insert(X(i), _truth(i).retract(rng.normal(size=6) * (0.05 if i % 2 else 0.002)))
        keys = list(b.estimate().keys())
        predicted = b._next_linearization_point(keys) if keys else None
        before = gtsam.Values(b.linearization_point()) if keys else None
        b.update(g, v, {X(i): float(i)}, [], cutoff=i - 6.0)
        if predicted is None:
            continue
        lin = b.linearization_point()
        for k in keys:
            if lin.exists(k):
                assert lin.atPose3(k).equals(predicted.atPose3(k), 1e-12), (i, gtsam.Symbol(k).index())
                moved += not lin.atPose3(k).equals(before.atPose3(k), 1e-12)
    assert moved >= 3   # the test saw variables relinearize, not only stay


def test_a_refreshed_window_reads_its_anchored_marginals_again_and_keeps_them_through_a_rebuild():
    """A refresh anchors each marginal (core/gauge.py); the next update reads it again
    where it linearizes (a new factor in the old one's slot), and a rebuild from the
    window's factors keeps it anchored."""
    cfg = EstimatorConfig().resolved("fixed_lag")
    # refreshed as soon as a frozen pose moves by 1e-4 (rad or m) from its linearization point
    b = make_backend("fixed_lag", isam2_params(cfg, relinearize_thresholds(cfg, ()), reuse_slots=True),
                     {"x": np.full(6, 1e-4)}, lambda k: "pose")
    rng = np.random.default_rng(5)
    refreshed = reread = 0
    for i in range(N):
        g = gtsam.NonlinearFactorGraph()
        for f in _factors(i):
            g.add(f)
        v = gtsam.Values()
        v.insert(X(i), _truth(i).retract(rng.normal(size=6) * 0.05))
        before = {id(f) for f, _, _ in b._held_anchored()}
        b.update(g, v, {X(i): float(i)}, [], cutoff=i - 4.0)
        reread += bool(before) and not before & set(b._anchored)
        refreshed += b.refresh() is not None
        if reread and b._held_anchored():   # a window that holds anchored marginals
            break
    assert refreshed >= 2 and reread >= 1
    held = b._held_anchored()
    assert held
    window = _held(b)
    graph = gtsam.NonlinearFactorGraph()   # in another order (the solver's rebuild puts the marginals last)
    for i in reversed(range(window.size())):
        graph.add(window.at(i))
    ids = {id(f) for f, _, _ in held}
    b.rebuild(graph, b.estimate(), {k: float(gtsam.Symbol(k).index()) for k in b.estimate().keys()})
    assert {id(f) for f, _, _ in b._held_anchored()} == ids


def test_a_value_read_with_its_type_named_is_the_one_read_without():
    """read_value(key, like): a double and a vector block read with the getter
    their initial value names, the same as the getters tried in turn."""
    from allsource.core.backend import read_value
    cfg = EstimatorConfig().resolved("fixed_lag")
    b = make_backend("fixed_lag", isam2_params(cfg, relinearize_thresholds(cfg, ()), reuse_slots=True))
    h, c = gtsam.symbol("h", 0), gtsam.symbol("c", 0)
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(gtsam.PriorFactorDouble(h, 1.25, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    g.add(gtsam.PriorFactorVector(c, np.array([2.0, -0.5]), gtsam.noiseModel.Isotropic.Sigma(2, 0.1)))
    v.insert(h, 0.0)
    v.insert(c, np.zeros(2))
    b.update(g, v, {h: 0.0, c: 0.0}, [])
    assert read_value(b, h, 0.0) == read_value(b, h) == pytest.approx(1.25)
    assert np.array_equal(read_value(b, c, np.zeros(2)), read_value(b, c))
    np.testing.assert_allclose(read_value(b, c, np.zeros(2)), [2.0, -0.5])


def _noisy_window(kind: str, seed: int = 3):
    """A turning chain with noisy odometry, position fixes and bearing-range landmarks
    each seen from three poses, through a 4 s window; iSAM2 checking every variable
    for relinearization and back-substituting in full, so that what the update
    computes does not depend on the Bayes tree's shape. Per update: the newest
    pose's estimate and its joint covariance with the one before."""
    cfg = EstimatorConfig().resolved("fixed_lag").model_copy(update={"wildfire_threshold": 0.0})
    b = _backend(kind, cfg)
    b.params.enablePartialRelinearizationCheck = False
    b._new()   # with the parameters changed
    rng = np.random.default_rng(seed)
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.01), np.full(3, 0.1)])
    br = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.1]))
    out = []
    for i in range(2 * N):
        g, v, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {X(i): float(i)}
        if i == 0:
            g.add(gtsam.PriorFactorPose3(X(0), _truth(0), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
        else:
            step = _truth(i - 1).between(_truth(i)).retract(rng.normal(size=6) * np.r_[np.full(3, 0.01), np.full(3, 0.1)])
            g.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), step, odo))
        if i % 3 == 0:
            g.add(gtsam.GPSFactor(X(i), _truth(i).translation() + rng.normal(size=3), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
        for j in range(max(i - 2, 0), i + 1):   # landmark j: 5 m left of pose j, seen from j, j + 1, j + 2
            pt = _truth(j).transformFrom(np.array([0.0, 5.0, 1.0]))
            if j == i:
                v.insert(L(j), pt + rng.normal(size=3) * 0.3)
            stamps[L(j)] = float(i)   # kept while it is observed
            bearing = _truth(i).bearing(gtsam.Point3(pt))
            g.add(gtsam.BearingRangeFactor3D(X(i), L(j), bearing, _truth(i).range(gtsam.Point3(pt)) + rng.normal() * 0.1, br))
        v.insert(X(i), _truth(i).retract(rng.normal(size=6) * 0.02))
        b.update(g, v, stamps, [], cutoff=i - 4.0, last=(X(i),))
        keys = [X(i - 1), X(i)] if i else [X(0)]
        out.append((b.estimate().atPose3(X(i)), b.joint_marginal_covariance(keys), set(b.estimate().keys())))
    return out


def test_the_states_last_order_solves_what_the_smoother_solves():
    """The fixed lag in its own elimination order (the newest state last, every window
    key re-eliminated when states leave) against GTSAM's IncrementalFixedLagSmoother:
    the same window, the same estimate and covariance at every update (measured: poses
    to 3e-14, covariances to 1.4e-14 of their largest entry); only the Bayes tree differs."""
    ours, smoother = _noisy_window("states_last"), _noisy_window("fixed_lag")
    for (p_a, c_a, k_a), (p_b, c_b, k_b) in zip(ours, smoother):
        assert k_a == k_b
        assert p_a.equals(p_b, 1e-9)
        np.testing.assert_allclose(c_a, c_b, rtol=1e-8, atol=1e-12 * np.abs(c_b).max())
    assert len(ours[-1][2]) < 4 * N   # states and landmarks left the window
