"""run.json: what a run did besides its trajectory, for `allsource report`.

Per sensor: readings received and rejected by reason. Per update: its time,
main-thread CPU, wall time, CustomFactor callbacks and health. The integrity
monitor's verdict on the run (health: status, reason, since). For a selection run,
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


def finite_or_none(x) -> float | None:
    """A number for JSON: NaN and infinities are null."""
    x = float(x)
    return x if math.isfinite(x) else None


def run_record(res, rig, **about) -> dict:
    """The record of a RunResult (runner.run) on `rig`; `about` adds free
    fields (the rig and log paths, the smoother). Each of its re-selections
    gives its own entry as plain data (`as_record(rig)`, selection/policy.py)."""
    sols, est = res.solutions, res.estimator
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
        "format": FORMAT, "allsource": version, "rig_name": rig.name, **about,
        "sensors": [{"id": s.id, "type": s.type, "rate_hz": s.rate_hz} for s in rig.sensors],
        "n_readings": int(res.n_measurements), "wall_s": float(res.wall_s),
        "real_time_factor": finite_or_none(span / res.wall_s) if res.wall_s > 0 and span > 0 else None,
        "per_sensor": per,
        "updates": {"t": [float(s.t) for s in sols], "t_update": [float(s.t_update) for s in sols],
                    "cpu_ms": [1e3 * float(s.cpu_s) for s in sols],
                    "wall_ms": [1e3 * float(s.wall_s) for s in sols],
                    "callbacks": [int(s.callbacks) for s in sols],
                    "health": [s.health for s in sols]},
        "selections": [r.as_record(rig) for r in res.reselections],
        # the integrity monitor's verdict (core/integrity.py); each update's is in "updates"
        "health": {"status": est.health, "reason": est.health_reason, "since": est.health_since},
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


__all__ = ["FORMAT", "finite_or_none", "read_run_record", "run_record", "write_run_record"]
