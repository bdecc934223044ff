"""Inference backends behind one seam.

The estimator hands a backend the factors and new values of each periodic
update, with a time stamp per new variable; the backend solves and reads
out. Two implementations:

- `FullHistoryBackend`: iSAM2 over the whole run (every variable kept). The
  offline answer; its cost per update grows with the run.
- `FixedLagBackend`: iSAM2 over a window, run the way
  `gtsam.IncrementalFixedLagSmoother` runs it (the variables to leave are
  eliminated first, then `ISAM2.marginalizeLeaves`): variables whose stamp
  falls behind the cutoff the estimator passes are marginalized, their
  factors becoming one linear factor on the variables they touched, so cost
  and memory stay bounded. The default for live runs. It drives iSAM2
  itself rather than through the wrapper class so that the ordering also
  puts the state read out next last: its covariance, read at every update,
  is then in the Bayes tree's root (with the wrapper's ordering it sat deep
  in the tree, and reading it cost 4-14 ms an update on Scenario 1).

The estimator, not the smoother, chooses the cutoff (see `update`), so the
variables marginalized at an update do not depend on which readings arrived
early: the same states leave the window in an in-order and a delayed run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import gtsam
import numpy as np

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
        `last`: keys to eliminate last (the state read out next), for a
        backend that orders its variables."""

    def leaving(self, stamps: dict[int, float], cutoff: float | None) -> tuple[float, list[int]]:
        """(edge, keys) that an update with these new stamps and this cutoff
        would marginalize (read their estimates before it)."""

    def iterate(self) -> None:
        """One more solver step without new data."""

    def estimate(self) -> gtsam.Values:
        """The current estimate of every variable the backend holds."""

    def value(self, key: int, getter: str):
        """One variable through a typed reader (e.g. 'calculateEstimatePose3')."""

    def marginal_covariance(self, key: int) -> np.ndarray:
        ...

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

    def estimate(self) -> gtsam.Values:
        return self._isam.calculateEstimate()

    def marginal_covariance(self, key: int) -> np.ndarray:
        return self._isam.marginalCovariance(key)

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

    def rebuild(self, graph, values, stamps) -> list[int]:
        isam = gtsam.ISAM2(self.params)
        res = isam.update(graph, values)
        self._isam = isam
        return [int(s) for s in res.getNewFactorsIndices()]


class FixedLagBackend(_Isam2Readout):
    """iSAM2 over a window: what the estimator's cutoff leaves behind is
    marginalized (IncrementalFixedLagSmoother's method, with our ordering)."""

    name = "fixed_lag"

    def __init__(self, params: gtsam.ISAM2Params):
        self.params = params
        self._new()

    def _new(self) -> None:
        self._isam = gtsam.ISAM2(self.params)
        self._stamps: dict[int, float] = {}   # every key the window holds, with its stamp
        self._newest = -np.inf
        self._frozen: set[int] | None = None

    def _edge(self, stamps, cutoff) -> tuple[float, float]:
        newest = max([self._newest, *stamps.values()])
        if newest == np.inf:
            raise ValueError("a variable stamped at infinity would marginalize every other one")
        if cutoff is None or not np.isfinite(newest):
            return -np.inf, newest
        return min(cutoff, newest), newest

    def leaving(self, stamps, cutoff):
        edge, _ = self._edge(stamps, cutoff)
        return edge, self._before(stamps, edge)

    def _before(self, stamps, edge) -> list[int]:
        """Keys stamped before edge, the new stamps taking precedence (no merged copy)."""
        old = [k for k, t in self._stamps.items() if t < edge and k not in stamps]
        return old + [k for k, t in stamps.items() if t < edge]

    def update(self, graph, values, stamps, removed, cutoff=None, last=()) -> UpdateResult:
        edge, newest = self._edge(stamps, cutoff)
        gone = self._before(stamps, edge)
        groups = extra = None
        if gone or last:
            # the keys that leave first (leaves of the tree, to marginalize), the state read out
            # next last (its marginal is then the root's). Marking every key re-eliminates the
            # whole window in that order, so whatever the tree was the leaving keys end up as
            # leaves; with cameras iSAM2 re-eliminates all of it at every update anyway
            group = dict.fromkeys(self._stamps, 1)
            group.update(dict.fromkeys(stamps, 1))
            group.update((k, 2) for k in last if k in group)
            group.update(dict.fromkeys(gone, 0))
            groups = gtsam.KeyGroupMap()
            for k, g in group.items():
                groups.insert2(k, g)    # insert2 keeps a key's first group: each key once
            if gone:
                extra = gtsam.KeyList()
                for k in self._stamps:
                    if k not in stamps:
                        extra.push_back(k)
        res = self._isam.update(graph, values, removed, groups, None, extra, False)  # may raise: copy after
        self._stamps.update(stamps)
        self._newest = newest
        if gone:
            leaves = gtsam.KeyList()
            for k in gone:
                leaves.push_back(k)
                del self._stamps[k]
            self._isam.marginalizeLeaves(leaves)
        self._frozen = None
        return UpdateResult([int(s) for s in res.getNewFactorsIndices()], gone, edge,
                            res.getVariablesRelinearized())

    def frozen(self) -> set[int]:
        if self._frozen is None:
            self._frozen = set(self._isam.getFixedVariables())
        return self._frozen

    def marginal_factors(self) -> list:
        # we add no LinearContainerFactor ourselves: each one is a marginal
        g = self._isam.getFactorsUnsafe()
        return [g.at(i) for i in range(g.size())
                if g.exists(i) and isinstance(g.at(i), gtsam.LinearContainerFactor)]

    def rebuild(self, graph, values, stamps) -> list[int]:
        self._new()
        return self.update(graph, values, stamps, []).slots

    @property
    def window_keys(self) -> int:
        return len(self._stamps)


def make_backend(kind: str, params: gtsam.ISAM2Params) -> Backend:
    if kind == "full":
        return FullHistoryBackend(params)
    if kind == "fixed_lag":
        return FixedLagBackend(params)
    raise ValueError(f"unknown smoother {kind!r} (full or fixed_lag)")


def read_value(backend: Backend, key: int):
    """The estimate of one variable whatever its type."""
    for getter in _GETTERS:
        try:
            return backend.value(key, getter)
        except RuntimeError:
            continue
    return backend.estimate().atOrientedPlane3(key)
