"""Baselines the tree selection is judged against.

- exhaustive oracle: every subset within budget that contains the motion
  source (the tree's root; without it there is no process model worth the
  name), judged by the same rule on the same window (`oracle_window`), and
  by the full-run error against the truth (`oracle_full`, the best subset a
  clairvoyant could pick);
- greedy: start from the motion source and keep adding the sensor with the
  largest gain of the index while the budget allows.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

from .budget import Budget, within_budget
from .config import SelectionConfig
from .evaluate import NodeEval
from .parallel import cpu_seconds, evaluate_many
from .ranking import score_sensors
from .replay import FullRun, full_runs
from .select import choose


def all_subsets(root: str, others, budget: Budget, rig, max_size: int | None = None):
    others = [s for s in others if s != root]
    out = []
    top = len(others) if max_size is None else max_size - 1
    for k in range(0, top + 1):
        for c in itertools.combinations(others, k):
            s = (root,) + c
            if within_budget(rig, s, budget):
                out.append(s)
    return out


@dataclass
class OracleResult:
    evals: list[NodeEval]
    chosen: tuple[str, ...]
    reason: str
    wall_s: float
    cpu_s: float = 0.0


def oracle_window(rig, measurements, cfg: SelectionConfig | None = None, available=None,
                  t0: float | None = None, registry=None) -> OracleResult:
    """Every subset within budget judged on the window by the selection's rule."""
    cfg = cfg or SelectionConfig()
    w, cpu = time.perf_counter(), cpu_seconds()
    ranking = [r.id for r in score_sensors(rig, None, None, available, registry, pins=cfg.pins)]
    subsets = all_subsets(ranking[0], ranking[1:], cfg.budget, rig)
    evals = evaluate_many(rig, measurements, subsets, cfg, t0, registry=registry)
    chosen, why, _ = choose(evals, cfg.drift_requirement_mps)
    return OracleResult(evals, chosen, why, time.perf_counter() - w, cpu_seconds() - cpu)


def oracle_full(rig, measurements, reference, root: str, others, budget: Budget | None = None,
                workers: int = 2) -> dict[frozenset, FullRun]:
    """Full-run error of every subset within budget (keyed by frozenset)."""
    subsets = all_subsets(root, others, budget or Budget(), rig)
    return {frozenset(r.sensors): r for r in full_runs(rig, measurements, subsets, reference, workers)}


def best_of_size(runs: dict[frozenset, FullRun], k: int) -> FullRun | None:
    c = [r for key, r in runs.items() if len(key) == k and r.stats is not None]
    return min(c, key=lambda r: r.rms) if c else None


@dataclass
class GreedyResult:
    steps: list[NodeEval] = field(default_factory=list)   # one per added sensor
    chosen: tuple[str, ...] = ()
    n_evaluated: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0


def greedy(rig, measurements, cfg: SelectionConfig | None = None, available=None,
           t0: float | None = None, registry=None) -> GreedyResult:
    """Add, one at a time, the sensor whose addition raises the index most;
    stops when nothing more fits the budget. `chosen` is the last set."""
    cfg = cfg or SelectionConfig()
    w, cpu = time.perf_counter(), cpu_seconds()
    ids = [r.id for r in score_sensors(rig, None, None, available, registry, pins=cfg.pins)]
    res = greedy_steps(ids, lambda subsets: evaluate_many(rig, measurements, subsets, cfg, t0, registry=registry),
                       lambda s: within_budget(rig, s, cfg.budget))
    res.wall_s = time.perf_counter() - w
    res.cpu_s = cpu_seconds() - cpu
    return res


def greedy_steps(ids, judge, fits) -> GreedyResult:
    """The greedy path from ids[0] alone: `judge(subsets) -> NodeEvals` scores
    the candidates (a replay, or figures already at hand), `fits(subset)` is the
    budget."""
    cur = (ids[0],)
    res = GreedyResult()
    res.steps.append(judge([cur])[0])
    res.n_evaluated = 1
    while True:
        cand = [cur + (s,) for s in ids if s not in cur and fits(cur + (s,))]
        if not cand:
            break
        ev = [e for e in judge(cand) if e.ok]
        res.n_evaluated += len(cand)
        if not ev:
            break
        best = max(ev, key=lambda e: e.index)
        res.steps.append(best)
        cur = best.sensors
    res.chosen = cur
    return res
