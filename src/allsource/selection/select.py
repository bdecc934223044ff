"""The selection itself (paper Fig. 3): rank, expand the tree, keep the nodes
within budget, judge them on the window, pick the argmax index
among those whose predicted drift rate meets the requirement (or among all
within budget when none does)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from ..evaluation.run_record import finite_or_none
from .budget import Budget, subset_cost, within_budget
from .config import SelectionConfig
from .evaluate import NodeEval
from .parallel import cpu_seconds, evaluate_many
from .ranking import RankedSensor, score_sensors
from .tree import Node, expand_tree, tree_nodes


@dataclass
class Selection:
    config: SelectionConfig
    ranking: list[RankedSensor]
    levels: list[list[Node]]
    evals: dict[frozenset, NodeEval]
    candidates: list[tuple[str, ...]]   # located nodes (within budget, see config.locate)
    meeting: list[tuple[str, ...]]
    chosen: tuple[str, ...]
    reason: str
    t0: float
    timing: dict = field(default_factory=dict)
    excluded: list[str] = field(default_factory=list)   # unaffordable even beside the root

    @property
    def index_note(self) -> str:
        c = self.config
        if c.index in ("velocity", "velocity_3d"):
            what = "horizontal velocity" if c.index == "velocity" else "velocity (3-D)"
            return (f"index = 1 / trace of the {what} covariance, (m/s)^-2, of the state at "
                    f"{self.t0 + c.window_s:g} s (the end of the window from {self.t0:g} s)")
        what = "pose+velocity" if c.grid_variables == "pose_velocity" else "pose"
        return (f"index = sigma_min of the joint marginal information of the {what} of states on a "
                f"common grid (every {c.grid_dt:g} s over [{self.t0:g}, {self.t0 + c.window_s:g}] s), "
                f"{c.scaling.describe()}")

    def eval_of(self, node_or_sensors) -> NodeEval | None:
        s = node_or_sensors.sensors if isinstance(node_or_sensors, Node) else node_or_sensors
        return self.evals.get(frozenset(s))

    def max_index_nodes(self) -> dict[int, tuple[str, ...]]:
        """Per level, the node with the largest index (of those evaluated),
        by the rule `choose` applies: indices within its tolerance are a tie,
        broken by the lower drift, so the mark is the node the selection would
        take at that level with no requirement."""
        out = {}
        for lv in self.levels:
            ev = [self.evals[n.key] for n in lv if n.key in self.evals and self.evals[n.key].ok]
            if ev:
                out[lv[0].level] = choose(ev, None)[0]
        return out

    def as_record(self, rig) -> dict:
        """The selection as plain data (run.json): the ranking and each level's nodes."""
        chosen = frozenset(self.chosen)
        levels = []
        for lv in self.levels:
            nodes = []
            for n in lv:
                ev = self.evals.get(n.key)
                cost = subset_cost(rig, n.sensors)
                nodes.append({
                    "sensors": list(n.sensors), "parents": [list(p) for p in n.parents],
                    "evaluated": ev is not None, "ok": bool(ev is not None and ev.ok),
                    "index": None if ev is None else finite_or_none(ev.index),
                    "drift_mps": None if ev is None else finite_or_none(ev.drift_mps),
                    "error": None if ev is None else ev.error,
                    "within_budget": bool(within_budget(rig, n.sensors, self.config.budget)),
                    "power_w": float(cost.power_w), "compute": float(cost.compute),
                    "chosen": n.key == chosen})
            levels.append(nodes)
        return {"t0": float(self.t0), "ranking": [r.id for r in self.ranking], "levels": levels,
                "chosen": list(self.chosen), "reason": self.reason, "summary": self.summary(),
                "budget": self.config.budget.describe(),
                "drift_requirement_mps": self.config.drift_requirement_mps}

    def summary(self) -> str:
        req = self.config.drift_requirement_mps
        lines = ["ranking: " + " > ".join(r.id for r in self.ranking),
                 f"budget: {self.config.budget.describe()}; requirement: "
                 + (f"drift < {req:.4f} m/s" if req else "none"),
                 self.index_note,
                 *([f"left out (over budget even beside {self.ranking[0].id}): {', '.join(self.excluded)}"]
                   if self.excluded else []),
                 f"chosen: {{{', '.join(self.chosen)}}} ({self.reason})"]
        return "\n".join(lines)


def choose(evals: list[NodeEval], requirement: float | None,
           index_rtol: float = 1e-2) -> tuple[tuple[str, ...], str, list]:
    """Argmax index among the nodes meeting the requirement (all nodes when
    none does). A sensor that does not touch what the index measures (sigma_min:
    the worst direction; velocity_3d and velocity: the velocity) changes it only by
    the linearization points it moves, so indices within `index_rtol` of the
    best are a tie, broken by the lower predicted drift rate."""
    ok = [e for e in evals if e.ok]
    if not ok:
        return (), "no candidate could be evaluated", []
    meeting = [e for e in ok if requirement is None or e.drift_mps < requirement]
    pool, why = (meeting, "max index among nodes meeting the drift requirement") if meeting else \
        (ok, "no node meets the drift requirement: max index within budget")
    top = max(e.index for e in pool)
    tied = [e for e in pool if e.index >= top * (1 - index_rtol)]
    best = min(tied, key=lambda e: (e.drift_mps, len(e.sensors)))
    if len(tied) > 1:
        why += f"; {len(tied)} within {index_rtol:g} of it, lowest drift taken"
    return best.sensors, why, [e.sensors for e in meeting]


def locate(nodes: list[Node], rig, cfg: SelectionConfig) -> list[tuple[str, ...]]:
    """The tree nodes the selection judges: those within budget (config.locate)."""
    within = [n.sensors for n in nodes if within_budget(rig, n.sensors, cfg.budget)]
    if cfg.locate == "maximal":
        keys = [frozenset(s) for s in within]
        within = [s for s, k in zip(within, keys) if not any(k < o for o in keys)]
    return within


def select_sensors(rig, measurements, cfg: SelectionConfig | None = None, available=None,
                   t0: float | None = None, evaluate_all: bool = False,
                   budget: Budget | None = None, registry=None) -> Selection:
    """Run the whole selection on the buffered window starting at t0 (the rig's
    initial time by default; the rig's `initial` must be the prior there).
    `available`: sensor ids to choose from (default: the whole rig).
    `evaluate_all`: also judge the tree nodes outside the budget (for reports).
    Without `cfg`, the rig's optional `selection:` block (or the defaults).
    `registry`: a custom SensorRegistry, used for the ranking and every candidate."""
    cfg = cfg or SelectionConfig.from_rig(rig)
    if budget is not None:
        cfg = cfg.model_copy(update={"budget": budget})
    t0 = rig.initial.t if t0 is None else t0
    timing = {}
    cpu = cpu_seconds()
    w = time.perf_counter()
    win = [m for m in measurements if t0 - 1e-9 <= m.t_valid <= t0 + cfg.window_s + 1e-9]
    ranking = score_sensors(rig, win, cfg.window_s, available, registry, pins=cfg.pins)
    # a sensor that does not fit the budget even beside the root alone can be in
    # no candidate: leave it out of the tree so it does not crowd out affordable ones
    ids = [r.id for r in ranking]
    ids = ids[:1] + [s for s in ids[1:] if within_budget(rig, (ids[0], s), cfg.budget)]
    excluded = [r.id for r in ranking if r.id not in ids]
    levels = expand_tree(ids, cfg.max_nodes, cfg.branching)
    timing["rank_tree_s"] = time.perf_counter() - w
    nodes = tree_nodes(levels)
    within = locate(nodes, rig, cfg)
    todo = [n.sensors for n in nodes] if evaluate_all else within
    w = time.perf_counter()
    evals = evaluate_many(rig, win, todo, cfg, t0, registry=registry)
    timing["evaluate_s"] = time.perf_counter() - w
    timing["n_evaluated"] = len(todo)
    by = {frozenset(e.sensors): e for e in evals}
    chosen, why, meeting = choose([by[frozenset(s)] for s in within], cfg.drift_requirement_mps)
    if not within:
        why = f"no tree node fits the budget ({cfg.budget.describe()})"
    timing["total_s"] = timing["rank_tree_s"] + timing["evaluate_s"]
    timing["cpu_s"] = cpu_seconds() - cpu
    return Selection(cfg, ranking, levels, by, within, meeting, chosen, why, t0, timing, excluded)


def describe_cost(rig, sensors) -> str:
    c = subset_cost(rig, sensors)
    return f"{c.n} sensors, {c.power_w:g} W, compute {c.compute:g}"


__all__ = ["Selection", "choose", "describe_cost", "locate", "select_sensors"]
