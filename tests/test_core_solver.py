"""The solver on its own terms: a failed backend update never reaches the
caller; it is recorded and counted, and the backend is rebuilt (Cholesky
giving way to QR) so the states still get solved and the run goes on."""

import logging

import numpy as np
import pytest

from allsource.core.transaction import Transaction
from allsource.estimator import Estimator
from allsource.measurement import Measurement as M
from allsource.rig import parse_rig

DROPPED = ("gps", "dropped: iSAM2 update failed")


def _rig(factorization="QR", **estimator):
    return parse_rig({"origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": 500.0},
                      "estimator": {"factorization": factorization, **estimator},
                      "sensors": [{"id": "gps", "type": "gps", "rate_hz": 5}]})


def _fixes(t0, t1):
    """Fixes at the origin every 0.2 s, t0 < t <= t1."""
    return [M.make("gps", round(0.2 * k, 1), [0.0, 0.0, 0.0]) for k in range(round(5 * t0) + 1, round(5 * t1) + 1)]


def _fail_next_update(monkeypatch, backend):
    """The backend's next update raises (as on an indeterminate system); the rest pass."""
    calls = []
    real = backend.update

    def update(*args, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("Indeterminate linear system detected near x3")
        return real(*args, **kw)
    monkeypatch.setattr(backend, "update", update)
    return calls


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level(logging.CRITICAL)


def test_a_failed_update_is_rebuilt_and_counted(monkeypatch):
    est = Estimator(_rig())
    for m in _fixes(0.0, 0.8):
        est.process(m)
    n_fixes = len(est.book.pending) - 2   # the first state's two priors
    _fail_next_update(monkeypatch, est.backend)
    sols = est.advance(1.0)               # the first update: it fails
    assert len(est.failed_updates) == 1 and "Indeterminate" in est.failed_updates[0]
    assert est.rebuilds == 1 and est.factorization_fallbacks == 0
    assert est.rejections[DROPPED] == n_fixes > 0   # the sensor's factors; priors and motion kept
    assert len(sols) == 1 and est.is_solved(est.timeline.first)
    for m in _fixes(0.8, 2.8):
        est.process(m)
    est.advance(3.0)
    assert len(est.failed_updates) == 1 and est.factor_count("gps") == 10   # the 2 s of fixes after it
    assert abs(est.solutions[-1].pose.translation()).max() < 0.5


def test_cholesky_gives_way_to_qr_and_keeps_every_reading(monkeypatch):
    est = Estimator(_rig("CHOLESKY"))
    assert est.backend.params.getFactorization() == "CHOLESKY"
    for m in _fixes(0.0, 0.8):
        est.process(m)
    _fail_next_update(monkeypatch, est.backend)
    est.advance(1.0)
    assert est.factorization_fallbacks == 1 and est.rebuilds == 1
    assert est.backend.params.getFactorization() == "QR"
    assert DROPPED not in est.rejections and est.factor_count("gps", window=True) == 4
    # QR took the update whole: a fallback, not a failed update
    assert not est.failed_updates


def test_a_cholesky_failure_qr_cannot_take_whole_is_a_failed_update(monkeypatch):
    est = Estimator(_rig("CHOLESKY"))
    for m in _fixes(0.0, 0.8):
        est.process(m)
    _fail_next_update(monkeypatch, est.backend)
    real = est.backend.rebuild
    tries = []

    def rebuild(graph, values, stamps):   # the rebuild with every factor fails, the one without the fixes passes
        tries.append(graph.size())
        if len(tries) == 1:
            raise RuntimeError("Indeterminate linear system detected near x3")
        return real(graph, values, stamps)
    monkeypatch.setattr(est.backend, "rebuild", rebuild)
    est.advance(1.0)
    assert est.factorization_fallbacks == 1 and len(tries) == 2 and tries[0] > tries[1]
    assert len(est.failed_updates) == 1 and "Indeterminate" in est.failed_updates[0]
    assert est.rejections[DROPPED] == 4


def test_without_rebuild_the_update_is_dropped_and_counted(monkeypatch):
    est = Estimator(_rig())
    est.rebuild_on_failure = False
    for m in _fixes(0.0, 0.8):
        est.process(m)
    _fail_next_update(monkeypatch, est.backend)
    assert est.advance(1.0) == []          # nothing solved: no solution, no exception
    assert est.rebuilds == 0 and len(est.failed_updates) == 1
    assert est.rejections[DROPPED] == 4 and est.factor_count() == 0


def test_an_empty_transaction_commits_nothing():
    est = Estimator(_rig())
    assert est.solver.commit(Transaction()) is None
    assert est.last_update is None and not est.failed_updates


def _covariances(rig, monkeypatch=None):
    est = Estimator(rig)
    if monkeypatch is not None:   # the window's elimination raises, as on an indeterminate system
        def fail(*args, **kw):
            raise RuntimeError("Indeterminate linear system detected near x3")
        monkeypatch.setattr(est.backend, "window_marginal_covariance", fail)
    for m in _fixes(0.0, 14.8):
        est.process(m)
    est.advance(15.0)
    return [s.position_cov for s in est.solutions]


def test_the_window_readout_is_the_bayes_trees_and_falls_back_to_it(monkeypatch):
    """`covariance_readout: window` on a window of states alone: the Bayes tree's
    covariance at every update (the fixed lag's 10 s window full after 10 s), and the
    Bayes tree's exactly where the window's elimination fails."""
    tree = _covariances(_rig())
    window = _covariances(_rig(covariance_readout="window"))
    assert len(window) == len(tree) == 15
    for a, b in zip(window, tree):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=0.0)
    fallen = _covariances(_rig(covariance_readout="window"), monkeypatch)
    assert all(np.array_equal(a, b) for a, b in zip(fallen, tree))


def _book_with_three_priors():
    import gtsam
    from allsource.core.factor_book import FactorBook
    book = FactorBook()
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    hs = [book.add(gtsam.PriorFactorDouble(k, 0.0, noise), "prior") for k in (1, 2, 2)]
    book.committed(hs, [4, 7, 9])
    book.pending.clear()
    return book, hs


def test_a_refresh_reslots_the_live_factors_as_a_full_recommit_would():
    """A refresh commits the same live factors to a new backend: `reslotted` gives the
    slots, handles and index by key that `recommitted` gives, without rebuilding the index."""
    moved = {4: 0, 7: 2, 9: 1}
    a, ha = _book_with_three_priors()
    b, hb = _book_with_three_priors()
    a.reslotted(moved)
    b.recommitted(hb, [moved[h.slot] for h in hb])
    assert [h.slot for h in ha] == [h.slot for h in hb] == [0, 2, 1]
    assert {s: ha.index(h) for s, h in a.live.items()} == {s: hb.index(h) for s, h in b.live.items()}
    assert {k: {ha.index(h) for h in v} for k, v in a._by_key.items()} == {1: {0}, 2: {1, 2}}
    assert a.count("prior") == 3 and a.total("prior") == 3
    # the index still serves the marginalization: the two factors on key 2 leave with it
    assert sorted(h.slot for h in a.marginalized([2])) == [1, 2] and list(a.live) == [0]


def test_a_log_held_whole_is_kept_out_of_the_collectors_passes():
    """`allsource run` and the bench hold a whole log in memory while it runs: it
    is frozen out of the cyclic collector's passes (re-entrant), and a reading
    of it is still freed when its last reference goes."""
    import gc
    import weakref

    from allsource.runner import log_out_of_collector

    class Reading:   # a tracked object with a weak reference to watch it go
        pass

    log = [Reading() for _ in range(1000)]
    watch = weakref.ref(log[0])
    assert gc.get_freeze_count() == 0
    with log_out_of_collector():
        frozen = gc.get_freeze_count()
        assert frozen >= len(log)
        with log_out_of_collector():
            assert gc.get_freeze_count() == frozen
        assert gc.get_freeze_count() == frozen   # the inner exit does not thaw the outer
        del log[0]
        assert watch() is None
    assert gc.get_freeze_count() == 0
