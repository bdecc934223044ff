"""A batch from its plan to its results: the runs found in the cache are
taken as they are, the others go to the executor, and the rows become the
results table and the HTML summary."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from . import executors
from .plan import Plan, RunSpec, expand, load_plan
from .run import RUNS, cached_row
from .summary import write_summary
from .table import write_table


def code_version() -> str:
    """The project's version and a hash of the sources a run executes: a run
    made by other code is never taken from the cache."""
    from importlib import metadata
    from ..selection.replay import RunCache
    try:
        version = metadata.version("allsource")
    except metadata.PackageNotFoundError:
        version = "unknown"
    return RunCache.fingerprint_of("batch", version)


def plan_runs(path: str | Path, registry=None) -> tuple[Plan, list[RunSpec]]:
    """The plan of a file and its runs (PlanError when it cannot be run)."""
    path = Path(path)
    plan = load_plan(path)
    return plan, expand(plan, path.resolve().parent, code_version(), registry)


@dataclass
class BatchResult:
    rows: list[dict]                 # one per run, in the plan's order
    ran: list[str] = field(default_factory=list)      # keys of the runs made now
    reused: list[str] = field(default_factory=list)   # keys taken from the cache
    wall_s: float = 0.0
    paths: dict[str, Path] = field(default_factory=dict)

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["status"] != "ok"]


def run_batch(specs: list[RunSpec], out: str | Path, name: str = "batch", workers: int | None = None,
              ray: str | None = None, progress: bool = True) -> BatchResult:
    """Make the runs not yet in out/runs: in this process (workers=1), on a
    process pool of `workers` (default: one per CPU), or on the Ray cluster
    at `ray`; then write results.parquet, results.csv and summary.html."""
    import os
    from ..progress import progress_bar
    out = Path(out)
    runs_dir = out / RUNS
    runs_dir.mkdir(parents=True, exist_ok=True)
    w = time.perf_counter()
    rows: dict[str, dict] = {}
    res = BatchResult([])
    for s in specs:
        row = cached_row(s, runs_dir)
        if row is not None:
            rows[s.key] = row
            res.reused.append(s.key)
    todo = [s for s in specs if s.key not in rows]
    failed = 0
    with progress_bar(f"{len(specs)} runs", len(specs), enabled=progress) as bar:
        bar(len(rows))

        def done(spec: RunSpec, row: dict) -> None:
            nonlocal failed
            rows[spec.key] = row
            res.ran.append(spec.key)
            failed += row["status"] != "ok"
            bar(len(rows), f"{len(rows)} of {len(specs)} runs done, {failed} failed")

        workers = workers or os.cpu_count() or 1
        if ray is not None:
            executors.ray_cluster(todo, runs_dir, done, ray)
        elif workers <= 1 or len(todo) <= 1:
            executors.serial(todo, runs_dir, done)
        else:
            executors.pool(todo, runs_dir, done, workers)
    res.rows = [rows[s.key] for s in specs]
    parquet, csv = write_table(res.rows, out)
    res.paths = {"parquet": parquet, "csv": csv, "summary": write_summary(res.rows, out, name)}
    res.wall_s = time.perf_counter() - w
    return res


__all__ = ["BatchResult", "code_version", "plan_runs", "run_batch"]
