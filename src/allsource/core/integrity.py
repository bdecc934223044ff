"""The integrity monitor: an estimate that no longer agrees with its own data
is flagged, never presented as good.

After each periodic update's commit and readout it tests three things, each
against its own bound (the rig's `estimator.integrity`):

- residuals: per sensor (and the motion model's, the bias chains'), the whitened residuals of the factors committed in
  the last `residual_updates` updates, at the current estimate, as a
  chi-square per degree of freedom (the newest factors are the least
  smoothed: a window that drifted away from what the sensors see shows
  there first; the older ones would only add cost);
- innovations: per sensor, the chi-squares the innovation gate computed for
  the readings it screened since the last update (each reading against the
  predicted state), as the median per degree of freedom;
- jump: the state solved at the previous update, read again now, against
  the estimate and position covariance reported then (a Mahalanobis
  distance, 3 dof).

An update that breaks any bound is inconsistent; `updates` inconsistent
updates in a row flag the run from the first of them. The flag stays: the
window keeps what led to it, so a later consistent update does not make the
run good again. The monitor only reads: the estimate is the same with it.
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict, deque
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .factor_book import FactorHandle
    from .innovation import InnovationGate
    from .solver import Solution, Solver

OK, INCONSISTENT = "ok", "inconsistent"


class IntegrityMonitor:
    def __init__(self, cfg, solver: "Solver", gate: "InnovationGate"):
        self.cfg = cfg   # the rig's estimator.integrity
        self.solver = solver
        self.gate = gate
        self.health = OK
        self.reason = ""
        self.since: float | None = None   # time of the first update of the flagged streak
        self._recent: deque[list[FactorHandle]] = deque(maxlen=cfg.residual_updates)
        self._streak: list[tuple[float, str]] = []   # (t, reason) of the inconsistent updates in a row
        self._previous: tuple[int, np.ndarray, np.ndarray] | None = None   # (state index, position, cov)

    def check(self, sol: "Solution", handles: list["FactorHandle"]) -> None:
        """Test one update (its solution, the factors it committed) and mark the solution."""
        innovations = self.gate.take_chi_squares()
        if not self.cfg.enabled:
            return
        self._recent.append(handles)
        stats = self.measure(innovations)
        sol.integrity = stats
        broken = self._broken(stats)
        if broken and self.health == OK:
            self._streak.append((sol.t, broken))
            if len(self._streak) >= self.cfg.updates:
                self.health, self.since = INCONSISTENT, self._streak[0][0]
                self.reason = (f"{self._streak[0][1]} ({len(self._streak)} updates in a row from "
                               f"t={self.since:.1f} s)")
        elif not broken:
            self._streak = []
        sol.health, sol.health_reason, sol.health_since = self.health, self.reason, self.since
        self._previous = (sol.index, np.asarray(sol.pose.translation(), float), sol.position_cov)

    def measure(self, innovations: list[tuple[str, float, int]]) -> dict:
        """{"residual": {sensor: chi2/dof}, "innovation": {sensor: median chi2/dof}, "jump": d2 or None}."""
        return {"residual": self._residuals(), "innovation": _per_dof(innovations), "jump": self._jump()}

    def _residuals(self) -> dict[str, float]:
        live = [h for hs in self._recent for h in hs if h.live]
        if not live:
            return {}
        try:
            values = self.solver.backend.estimate({k for h in live for k in h.keys})
        except RuntimeError:   # an indeterminate system (the solver rebuilds it before the next update)
            return {}
        acc: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
        for h in live:
            try:
                chi2 = 2.0 * h.factor.error(values)
            except RuntimeError:   # a projection behind its camera (CheiralityException): no residual to test
                continue
            if not math.isfinite(chi2):
                chi2 = math.inf
            a = acc[h.sensor or h.kind]   # the motion model's, the bias chains' under their kind
            a[0] += chi2
            a[1] += h.factor.dim()
        return {sid: chi2 / dof for sid, (chi2, dof) in acc.items() if dof}

    def _jump(self) -> float | None:
        if self._previous is None:
            return None
        index, p, C = self._previous
        s = self.solver.graph.by_index.get(index)
        if s is None or s.pose not in self.solver.graph.committed:
            return None
        try:
            now = np.asarray(self.solver.backend.value(s.pose, "calculateEstimatePose3").translation(), float)
            d = now - p
            d2 = float(d @ np.linalg.solve(C, d))
        except (RuntimeError, np.linalg.LinAlgError):   # marginalized meanwhile, or a singular covariance
            return None
        return d2 if math.isfinite(d2) else math.inf

    def _broken(self, stats: dict) -> str:
        """Why this update is inconsistent ("" when it is not): the worst excess."""
        c = self.cfg
        worst, why = 1.0, ""
        for sid, x in stats["residual"].items():
            if x / c.residual_chi2_dof > worst:
                worst, why = x / c.residual_chi2_dof, (f"{sid}: residual chi-square {x:.3g} per dof "
                                                       f"(bound {c.residual_chi2_dof:g})")
        for sid, x in stats["innovation"].items():
            if x / c.innovation_chi2_dof > worst:
                worst, why = x / c.innovation_chi2_dof, (f"{sid}: innovation chi-square {x:.3g} per dof "
                                                         f"(bound {c.innovation_chi2_dof:g})")
        j = stats["jump"]
        if j is not None and j / c.jump_chi2 > worst:
            why = f"solution jump: {math.sqrt(j):.3g} sigma (bound {math.sqrt(c.jump_chi2):.3g})"
        return why


def _per_dof(chi_squares: list[tuple[str, float, int]]) -> dict[str, float]:
    """Per sensor, the median chi-square per dof of its readings: one odd
    reading (which the gate refuses) does not make the update inconsistent."""
    acc: dict[str, list[float]] = defaultdict(list)
    for sid, x, dof in chi_squares:
        acc[sid].append(x / dof)
    return {sid: statistics.median(xs) for sid, xs in acc.items()}
