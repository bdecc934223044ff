"""run.json: what a run did besides its trajectory, for `allsource report`.

Per sensor: readings received and rejected by reason. Per update: its time,
main-thread CPU, wall time and CustomFactor callbacks. For a selection run,
every re-selection with its ternary tree (nodes, parents, index, predicted
drift, cost, within budget or not, chosen). Plain JSON, so that any tool can
read it; `format` names the layout.
"""

from __future__ import annotations

import json
import math
from importlib import metadata
from pathlib import Path

FORMAT = "allsource-run/1"


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def selection_tree(sel, rig) -> dict:
    """A Selection as plain data: the ranking and each level's nodes."""
    from ..selection.budget import subset_cost, within_budget
    chosen = frozenset(sel.chosen)
    levels = []
    for lv in sel.levels:
        nodes = []
        for n in lv:
            ev = sel.evals.get(n.key)
            cost = subset_cost(rig, n.sensors)
            nodes.append({
                "sensors": list(n.sensors), "parents": [list(p) for p in n.parents],
                "evaluated": ev is not None, "ok": bool(ev is not None and ev.ok),
                "index": None if ev is None else _num(ev.index),
                "drift_mps": None if ev is None else _num(ev.drift_mps),
                "error": None if ev is None else ev.error,
                "within_budget": bool(within_budget(rig, n.sensors, sel.config.budget)),
                "power_w": float(cost.power_w), "compute": float(cost.compute),
                "chosen": n.key == chosen})
        levels.append(nodes)
    return {"t0": float(sel.t0), "ranking": [r.id for r in sel.ranking], "levels": levels,
            "chosen": list(sel.chosen), "reason": sel.reason, "summary": sel.summary(),
            "budget": sel.config.budget.describe(),
            "drift_requirement_mps": sel.config.drift_requirement_mps}


def run_record(res, rig, **about) -> dict:
    """The record of a RunResult (runner.run) on `rig`; `about` adds free
    fields (the rig and log paths, the smoother)."""
    sols = res.solutions
    per = {sid: {"received": int(n), "rejected": {k: int(v) for k, v in rej.items()}}
           for sid, (n, rej) in res.per_sensor().items()}
    try:
        version = metadata.version("allsource")
    except metadata.PackageNotFoundError:   # a source tree without an install
        version = "unknown"
    span = 0.0
    if sols:
        span = sols[-1].t_update - sols[0].t_update
    rec = {
        "format": FORMAT, "allsource": version, **about,
        "sensors": [{"id": s.id, "type": s.type, "rate_hz": s.rate_hz} for s in rig.sensors],
        "n_readings": int(res.n_measurements), "wall_s": float(res.wall_s),
        "real_time_factor": _num(span / res.wall_s) if res.wall_s > 0 and span > 0 else None,
        "per_sensor": per,
        "updates": {"t": [float(s.t) for s in sols], "t_update": [float(s.t_update) for s in sols],
                    "cpu_ms": [1e3 * float(s.cpu_s) for s in sols],
                    "wall_ms": [1e3 * float(s.wall_s) for s in sols],
                    "callbacks": [int(s.callbacks) for s in sols]},
        "selections": [{"t": float(r.t), "trigger": [f"{e.kind} {e.sensor_id or ''}".strip() for e in r.trigger],
                        "available": list(r.available), "chosen": list(r.chosen), "wall_s": float(r.wall_s),
                        "applied_t": None if r.applied_t is None else float(r.applied_t),
                        "tree": None if r.selection is None else selection_tree(r.selection, rig)}
                       for r in res.reselections],
    }
    return rec


def write_run_record(path: str | Path, rec: dict) -> Path:
    path = Path(path)
    path.write_text(json.dumps(rec, indent=1, allow_nan=False))
    return path


def read_run_record(path: str | Path) -> dict:
    path = Path(path)
    rec = json.loads(path.read_text())
    if not isinstance(rec, dict) or rec.get("format") != FORMAT:
        raise ValueError(f"{path}: not an allsource run record (format {FORMAT!r} expected)")
    return rec


__all__ = ["FORMAT", "read_run_record", "run_record", "selection_tree", "write_run_record"]
