"""Inference backends behind one seam.

The estimator hands a backend the factors and new values of each periodic
update, with a time stamp per new variable; the backend solves and reads
out. Two implementations:

- `FullHistoryBackend`: iSAM2 over the whole run (every variable kept). The
  offline answer; its cost per update grows with the run.
- `FixedLagBackend`: `gtsam.IncrementalFixedLagSmoother` (iSAM2 inside).
  Variables whose stamp falls behind the cutoff the estimator passes are
  marginalized: their factors become one linear factor on the variables
  they touched, so cost and memory stay bounded. The default for live runs.
  With `order="states_last"` it drives `gtsam.ISAM2` itself in the smoother's
  way, the newest state's keys eliminated last (see `_ordered_update`).

The estimator, not the smoother, chooses the cutoff (see `update`), so the
variables marginalized at an update do not depend on which readings arrived
early: the same states leave the window in an in-order and a delayed run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import gtsam
import numpy as np

from .gauge import AnchoredMarginal, anchored as anchored_marginal

# typed readers of one variable, tried in turn (the wrapper has one per type)
_GETTERS = ("calculateEstimatePoint3", "calculateEstimateVector", "calculateEstimateConstantBias",
            "calculateEstimateDouble", "calculateEstimatePose3")   # landmarks first: the most read


@dataclass
class UpdateResult:
    slots: list[int]               # backend factor index of each new factor, in order
    marginalized: list[int]        # keys that left the window in this update
    edge: float = -np.inf          # keys stamped before this were marginalized
    relinearized: int = 0          # variables relinearized (diagnostics)


class Backend(Protocol):
    """What the estimator needs from an incremental smoother."""

    params: gtsam.ISAM2Params

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               stamps: dict[int, float], removed: list[int], cutoff: float | None = None,
               last: tuple[int, ...] = ()) -> UpdateResult:
        """Add factors and values (stamps: a time per new or refreshed key),
        remove factor slots, solve; marginalize keys stamped before `cutoff`.
        `last`: the newest state's keys, for a backend that orders its
        elimination (eliminated last, its marginal is the root clique's)."""

    def leaving(self, stamps: dict[int, float], cutoff: float | None) -> tuple[float, list[int]]:
        """(edge, keys) that an update with these new stamps and this cutoff
        would marginalize (read their estimates before it)."""

    def iterate(self) -> None:
        """One more solver step without new data."""

    def estimate(self, keys=None) -> gtsam.Values:
        """The current estimate of every variable the backend holds (of `keys` only:
        what a few factors need, without the whole window)."""

    def value(self, key: int, getter: str):
        """One variable through a typed reader (e.g. 'calculateEstimatePose3')."""

    def marginal_covariance(self, key: int) -> np.ndarray:
        ...

    def window_marginal_covariance(self, key: int, later: list[int], last: list[int]) -> np.ndarray:
        """The marginal covariance of `key` (one of `last`) from the window's factors
        linearized where the backend holds them, eliminated afresh: the keys of `later`
        after all others, then those of `last`, in their order."""

    def joint_marginal_information(self, keys: list[int]) -> np.ndarray:
        ...

    def joint_marginal_covariance(self, keys: list[int]) -> np.ndarray:
        ...

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """The factors held now (slots of removed factors are empty)."""

    def linearization_point(self) -> gtsam.Values:
        ...

    def marginal_factors(self) -> list[gtsam.NonlinearFactor]:
        """The factors marginalization made (they belong to no sensor)."""

    def frozen(self) -> set[int]:
        """Variables of marginal factors: iSAM2 never relinearizes them again."""

    def refresh(self) -> dict[int, int] | None:
        """If a frozen variable's estimate has moved from its linearization
        point by more than its relinearization threshold: start afresh at the
        current estimate (the marginal factors keep their Jacobians, their
        right-hand sides shifted to the new point) and return each old factor
        slot's new one; else None. If the new window cannot be solved it raises
        RuntimeError and keeps the old one."""

    def rebuild(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                stamps: dict[int, float]) -> list[int]:
        """Start afresh from these factors (a failed update may have left the
        Bayes tree half changed); returns the new slots, in order."""


def isam2_params(cfg, thresholds: gtsam.ISAM2ThresholdMap, reuse_slots: bool) -> gtsam.ISAM2Params:
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(thresholds)
    p.relinearizeSkip = cfg.relinearize_skip
    p.setFactorization(cfg.factorization)
    p.enablePartialRelinearizationCheck = True
    if cfg.optimizer == "dogleg":
        d = gtsam.ISAM2DoglegParams()
        d.setWildfireThreshold(cfg.wildfire_threshold)
        p.setOptimizationParams(d)
    else:
        p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(cfg.wildfire_threshold))
    # a bounded graph frees slots all the time; without reuse its slot vector grows forever
    p.findUnusedFactorSlots = reuse_slots
    return p


class _Isam2Readout:
    """Readouts shared by both backends (`_isam` is the gtsam.ISAM2 inside)."""

    _isam: gtsam.ISAM2

    def value(self, key: int, getter: str):
        return getattr(self._isam, getter)(key)

    def estimate(self, keys=None) -> gtsam.Values:
        if keys is None:
            return self._isam.calculateEstimate()
        return self._isam.calculateEstimate(gtsam.KeyVector(sorted(keys)))

    def marginal_covariance(self, key: int) -> np.ndarray:
        # the marginal eliminated by Cholesky (the Bayes tree's default), whatever the
        # factorization: with QR, iSAM2's marginalCovariance eliminates the cliques on the way
        # by QR, and the newest state's was a third of a camera rig's run. QR where Cholesky fails
        try:
            return np.linalg.inv(self._isam.marginalFactor(key).information())
        except RuntimeError:
            return self._isam.marginalCovariance(key)

    def window_marginal_covariance(self, key: int, later: list[int], last: list[int]) -> np.ndarray:
        # the system the Bayes tree was made from (every factor linearized at the linearization
        # point; the marginals are linear already), eliminated with the landmarks and other
        # variables that are not states first: the root then holds the newest states only, and
        # the marginal is read from it instead of from a root of hundreds of landmarks
        lin = self._isam.getLinearizationPoint()
        linear = self._isam.getFactorsUnsafe().linearize(lin)
        tail = [k for k in last if lin.exists(k)]
        colamd = gtsam.Ordering.ColamdConstrainedLastGaussianFactorGraph(
            linear, gtsam.KeyVector([k for k in later if lin.exists(k)] + tail))
        ordering = gtsam.Ordering()
        for i in range(colamd.size()):
            if colamd.at(i) not in tail:
                ordering.push_back(colamd.at(i))
        for k in tail:
            ordering.push_back(k)
        return np.linalg.inv(linear.eliminateMultifrontal(ordering).marginalFactor(key).information())

    def joint_marginal_information(self, keys: list[int]) -> np.ndarray:
        return self._isam.jointMarginalInformation(gtsam.KeyVector(keys)).fullMatrix()

    def joint_marginal_covariance(self, keys: list[int]) -> np.ndarray:
        return self._isam.jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()

    def factors(self) -> gtsam.NonlinearFactorGraph:
        return self._isam.getFactorsUnsafe()

    def linearization_point(self) -> gtsam.Values:
        return self._isam.getLinearizationPoint()

    def iterate(self) -> None:
        self._isam.update()


class FullHistoryBackend(_Isam2Readout):
    """iSAM2 over the whole run: nothing is marginalized."""

    name = "full"

    def __init__(self, params: gtsam.ISAM2Params):
        self.params = params
        self._isam = gtsam.ISAM2(params)

    def leaving(self, stamps, cutoff):
        return -np.inf, []

    def update(self, graph, values, stamps, removed, cutoff=None, last=()) -> UpdateResult:
        res = self._isam.update(graph, values, removed)
        return UpdateResult([int(s) for s in res.getNewFactorsIndices()], [], -np.inf,
                            res.getVariablesRelinearized())

    def marginal_factors(self) -> list:
        return []

    def frozen(self) -> set[int]:
        return set()

    def refresh(self) -> dict[int, int] | None:
        return None

    def rebuild(self, graph, values, stamps) -> list[int]:
        isam = gtsam.ISAM2(self.params)
        res = isam.update(graph, values)
        self._isam = isam
        return [int(s) for s in res.getNewFactorsIndices()]


class FixedLagBackend(_Isam2Readout):
    """gtsam.IncrementalFixedLagSmoother, marginalizing what the estimator's
    cutoff leaves behind."""

    name = "fixed_lag"

    def __init__(self, params: gtsam.ISAM2Params, stale: dict[str, np.ndarray] | None = None,
                 kind_of: Callable[[int], str | None] | None = None, order: str = "smoother"):
        self.params = params
        if order not in ("smoother", "states_last"):
            raise ValueError(f"unknown fixed-lag order {order!r} (smoother or states_last)")
        self._order = order
        self._last: tuple[int, ...] = ()   # the newest state's keys, as the estimator last named them
        # per key character, how far a frozen variable may move from its linearization point
        # before `refresh` starts afresh (None: never)
        self._stale = stale
        # a key's kind for the gauge (core/gauge.py; None: unknown). Given, a refresh anchors
        # each marginal so that it answers the gauge as where it was made
        self._kind_of = kind_of
        # id of an anchored factor -> (it, the marginal it was read from, its slot)
        self._anchored: dict[int, tuple[gtsam.LinearContainerFactor, AnchoredMarginal, int]] = {}
        self.refreshes = 0
        self._new()

    def _new(self) -> None:
        if self._order == "smoother":
            self._smoother = gtsam.IncrementalFixedLagSmoother(1e9, self.params)
            self._isam = self._smoother.getISAM2()
        else:
            self._smoother = None
            self._isam = gtsam.ISAM2(self.params)
        self._updates = 0   # the smoother's updates (iSAM2 relinearizes at every relinearizeSkip-th)
        # our copy of the smoother's stamps: it marginalizes the keys stamped before
        # (its newest stamp - its lag), so the keys it will drop can be named here
        self._stamps: dict[int, float] = {}
        self._newest = -np.inf
        self._frozen: set[int] | None = None

    def _lag(self, stamps, cutoff) -> tuple[float, float, float]:
        newest = max([self._newest, *stamps.values()])
        if newest == np.inf:
            raise ValueError("a variable stamped at infinity would marginalize every other one")
        if cutoff is None or not np.isfinite(newest):
            return 1e9, -np.inf, newest
        lag = max(newest - cutoff, 0.0)
        return lag, newest - lag, newest     # the smoother computes exactly this double as its edge

    def leaving(self, stamps, cutoff):
        _, edge, _ = self._lag(stamps, cutoff)
        return edge, self._before(stamps, edge)

    def _before(self, stamps, edge) -> list[int]:
        """Keys stamped before edge, the new stamps taking precedence (no merged copy)."""
        old = [k for k, t in self._stamps.items() if t < edge and k not in stamps]
        return old + [k for k, t in stamps.items() if t < edge]

    def update(self, graph, values, stamps, removed, cutoff=None, last=()) -> UpdateResult:
        if last:
            self._last = tuple(last)
        return self._update(graph, values, stamps, removed, cutoff, self._to_read_again())

    def _update(self, graph, values, stamps, removed, cutoff, again) -> UpdateResult:
        """`update`, with the anchored marginals to read again and where (`_to_read_again`)."""
        lag, edge, _ = self._lag(stamps, cutoff)
        gone = self._before(stamps, edge)
        ours = graph.size()
        held, x = again
        if held:
            fresh = [(m.at(x), m) for _, m, _ in held]
            graph, removed = gtsam.NonlinearFactorGraph(graph), list(removed) + [slot for _, _, slot in held]
            for f, _ in fresh:
                graph.add(f)
        self._updates += 1
        if self._smoother is None:   # may raise: our copy is changed after it
            res = self._ordered_update(graph, values, stamps, removed, gone)
        else:
            self._smoother.setSmootherLag(lag)
            self._smoother.update(graph, values, stamps, removed)
            self._isam = self._smoother.getISAM2()
            res = self._smoother.getISAM2Result()
        self._frozen = None
        self._stamps.update(stamps)
        self._newest = max([self._newest, *stamps.values()])
        for k in gone:
            del self._stamps[k]
        slots = [int(s) for s in res.getNewFactorsIndices()]
        if held:
            for f, _, _ in held:
                del self._anchored[id(f)]
            self._anchored.update({id(f): (f, m, slot) for (f, m), slot in zip(fresh, slots[ours:])})
        return UpdateResult(slots[:ours], gone, edge, res.getVariablesRelinearized())

    def _ordered_update(self, graph, values, stamps, removed, gone) -> gtsam.ISAM2Result:
        """The smoother's update on iSAM2 itself, with the newest state last: what
        leaves is eliminated first (group 0), the newest state's keys last (group 2),
        every other window key between; then what leaves is marginalized. The newest
        state then sits in the root clique, whose marginal is a dense read of a few
        dozen rows, where the smoother's order leaves there the landmarks the update's
        new factors observed (Scenario 1: 6 ms a read). The wrapper exposes no clique,
        so an update that marginalizes re-eliminates every window key (the smoother
        marks only the cliques below the leaving ones; Scenario 1 re-eliminated most
        of its window either way)."""
        window = self._stamps.keys() | stamps.keys()
        gone_set = set(gone)
        last = {k for k in self._last if k in window and k not in gone_set}
        label = {k: 0 if k in gone_set else 2 if k in last else 1 for k in window}
        # numbered 0, 1, ... without a gap: CCOLAMD's ordering drops keys past an empty group
        rank = {g: i for i, g in enumerate(sorted(set(label.values())))}
        groups = gtsam.KeyGroupMap()
        for k, g in label.items():
            groups.insert2(k, rank[g])
        marked = gtsam.KeyList()
        for k in (window if gone else last):
            if self._isam.valueExists(k):   # the new keys are re-eliminated anyway
                marked.push_back(k)
        res = self._isam.update(graph, values, list(removed), groups, None, marked)
        if gone:
            leaving = gtsam.KeyList()
            for k in gone:
                leaving.push_back(k)
            self._isam.marginalizeLeaves(leaving)
        return res

    def _next_linearization_point(self, keys) -> gtsam.Values:
        """Where the next update will linearize these keys: iSAM2 moves a variable's
        linearization point by its delta where that passes its threshold, at every
        relinearizeSkip-th update, before it linearizes the update's new factors."""
        lin, delta = self._isam.getLinearizationPoint(), self._isam.getDelta()
        now = (self._updates + 1) % max(self.params.relinearizeSkip, 1) == 0
        moved = gtsam.VectorValues()
        for k in keys:
            th = None if self._stale is None else self._stale.get(chr(gtsam.Symbol(k).chr()))
            if now and th is not None and delta.exists(k) and np.any(np.abs(delta.at(k)) > th):
                moved.insert(k, delta.at(k))
        return lin.retract(moved)

    def _to_read_again(self) -> tuple[list[tuple], gtsam.Values | None]:
        """The anchored marginals held whose variables the next update relinearizes, and
        where. Each is read again there, as a nonlinear factor would be: read where the
        refresh left its variables while they relinearize, it would gain heading
        information again (the next update usually marginalizes it away with its state,
        from that reading)."""
        held = self._held_anchored()
        if not held:
            return [], None
        x = self._next_linearization_point({k for _, m, _ in held for k in m.keys})
        return [h for h in held if h[1].read_elsewhere(x)], x

    def _held_anchored(self) -> list[tuple]:
        """The anchored marginals the window still holds, as (factor, marginal, slot)."""
        if not self._anchored:
            return []
        g = self._isam.getFactorsUnsafe()
        held = [(f, m, slot) for f, m, slot in self._anchored.values()
                if slot < g.size() and g.exists(slot) and g.at(slot) is f]
        if len(held) < len(self._anchored):
            self._anchored = {id(f): (f, m, slot) for f, m, slot in held}
        return held

    def frozen(self) -> set[int]:
        if self._frozen is None:
            self._frozen = set(self._isam.getFixedVariables())
        return self._frozen

    def refresh(self) -> dict[int, int] | None:
        # a freshly built iSAM2 has no fixed variables. iSAM2's marginal factors carry no
        # linearization point (they are read in the delta of the frozen point), so each is
        # given it first: a LinearContainerFactor with its point, linearized at the new one,
        # keeps its Jacobian and shifts its b (the fixed-Jacobian prior of sliding-window VIO),
        # while every factor it was made beside relinearizes again. With the keys' kinds, each
        # is read at the new point with its answer to the gauge kept instead (core/gauge.py)
        if self._stale is None or not self._drifted():
            return None
        g = self._isam.getFactorsUnsafe()
        lin = self._isam.getLinearizationPoint()
        values, stamps = self._isam.calculateEstimate(), dict(self._stamps)
        slots = [i for i in range(g.size()) if g.exists(i)]
        graph = gtsam.NonlinearFactorGraph()
        anchored = {}
        for i in slots:
            f = g.at(i)
            if isinstance(f, gtsam.LinearContainerFactor):
                # one anchored before is read again from where it was made; any other is
                # linearized at the point it is read at and anchored there (the container
                # keeps its keys' values only), or, a key's kind unknown, kept as it is
                m = self._anchored.get(id(f), (None, None, None))[1]
                if m is None:
                    lf = f.linearize(lin)
                    m = None if self._kind_of is None else anchored_marginal(lf, lin, self._kind_of)
                if m is None:
                    f = gtsam.LinearContainerFactor(lf, lin)
                else:
                    f = m.at(values)
                    anchored[i] = (f, m)
            graph.add(f)
        old = self._smoother, self._isam, self._stamps, self._newest, self._frozen, self._anchored
        self._new()
        self._anchored = {}
        try:
            new = dict(zip(slots, self.update(graph, values, stamps, []).slots))
            # those the window holds (the others left with their states); each factor kept
            # alive, so that the graph hands back this object and its id names it
            self._anchored = {id(f): (f, m, new[i]) for i, (f, m) in anchored.items()}
            again = self._to_read_again()
            if again[0]:
                # the window's variables relinearize at the next update and its anchored
                # marginals are read again there: done now, in an update with no data, so
                # that the next one does not wait for it
                self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [], None, again)
        except RuntimeError:
            # the window as it was, frozen but whole: a failed refresh loses nothing
            self._smoother, self._isam, self._stamps, self._newest, self._frozen, self._anchored = old
            raise
        self.refreshes += 1
        return new

    def _drifted(self) -> bool:
        frozen = self.frozen()
        if not frozen:
            return False
        delta = self._isam.getDelta()
        for k in frozen:
            th = self._stale.get(chr(gtsam.Symbol(k).chr()))
            if th is not None and delta.exists(k) and np.any(np.abs(delta.at(k)) > th):
                return True
        return False

    def marginal_factors(self) -> list:
        # every LinearContainerFactor is a marginal: iSAM2's, or one a refresh anchored
        g = self._isam.getFactorsUnsafe()
        out = [g.at(i) for i in range(g.size()) if g.exists(i)]
        return [f for f in out if isinstance(f, gtsam.LinearContainerFactor)]

    def rebuild(self, graph, values, stamps) -> list[int]:
        self._new()
        held, self._anchored = self._anchored, {}
        slots = self.update(graph, values, stamps, []).slots
        # the anchored marginals the new window holds (the graph hands back the same objects)
        g = self._isam.getFactorsUnsafe()
        where = {id(g.at(i)): i for i in range(g.size()) if g.exists(i)}
        self._anchored = {k: (f, m, where[k]) for k, (f, m, _) in held.items() if k in where}
        return slots

    @property
    def window_keys(self) -> int:
        return len(self._stamps)


def make_backend(kind: str, params: gtsam.ISAM2Params, stale: dict[str, np.ndarray] | None = None,
                 kind_of: Callable[[int], str | None] | None = None, order: str = "smoother") -> Backend:
    """`stale`: the fixed lag's thresholds of `FixedLagBackend.refresh` (None: it never refreshes);
    `kind_of`: a key's kind for the gauge (core/gauge.py), which its refresh keeps; `order`: the
    fixed lag's elimination order (smoother or states_last)."""
    if kind == "full":
        return FullHistoryBackend(params)
    if kind == "fixed_lag":
        return FixedLagBackend(params, stale, kind_of, order)
    raise ValueError(f"unknown smoother {kind!r} (full or fixed_lag)")


def read_value(backend: Backend, key: int, like=None):
    """The estimate of one variable whatever its type. `like`: a value of the
    variable's as it was inserted (a bias block's initial value), which names the
    getter at once: a wrong getter computes the estimate and then raises."""
    if isinstance(like, float) or (isinstance(like, int) and not isinstance(like, bool)):
        return backend.value(key, "calculateEstimateDouble")
    if isinstance(like, np.ndarray):   # inserted by Values.insert's first array overload, a Vector
        return backend.value(key, "calculateEstimateVector")
    for getter in _GETTERS:
        try:
            return backend.value(key, getter)
        except RuntimeError:
            continue
    return backend.estimate().atOrientedPlane3(key)
