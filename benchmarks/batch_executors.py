"""`allsource bench --executors PLAN`: one plan run three times from scratch,
one run after another, on a local pool of 2 and on Ray started on this
machine: the wall time of each, the pool's speedup, the online positions of
every run compared across the three, and what a run costs (memory, CPU, the
sizes of what moves), for docs/scale.md."""

from __future__ import annotations

import os
import pickle
import shutil
import time
from pathlib import Path

import numpy as np

from allsource.batch import plan_runs, run_batch
from allsource.trajectory_io import read_solutions_csv
from .bench_raw import machine_anchor


def _positions(folder: Path, key: str) -> np.ndarray:
    return read_solutions_csv(folder / "runs" / key / "solutions.csv")[1]


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.is_dir() else path.stat().st_size


def compare_executors(plan_path: str | Path, out: str | Path, workers: int = 2, echo=print) -> dict:
    plan, specs = plan_runs(plan_path)
    out = Path(out)
    rep = {"plan": str(plan_path), "runs": len(specs), "cpus": os.cpu_count(), "load_before": os.getloadavg(),
           "anchor_before": machine_anchor(), "executors": {}}
    kinds = [("serial", {"workers": 1}), (f"pool of {workers}", {"workers": workers})]
    try:
        import ray
        kinds.append(("ray local", {"ray": "local"}))
    except ImportError:
        ray = None
        echo("ray is not installed (pip install 'allsource[ray]'): no Ray figure")
    rows = {}
    for name, kw in kinds:
        d = out / name.replace(" ", "_")
        shutil.rmtree(d, ignore_errors=True)   # from scratch: nothing from the cache
        w = time.perf_counter()
        if "ray" in kw:   # the cluster's start, timed on its own
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
        start = time.perf_counter() - w
        res = run_batch(specs, d, plan.name, progress=False, **kw)
        wall = time.perf_counter() - w
        if "ray" in kw:
            ray.shutdown()
        rows[name] = (d, res.rows)
        rep["executors"][name] = {"wall_s": wall, "start_s": start if "ray" in kw else None,
                                  "failed": len(res.failed), "load_after": os.getloadavg()}
        echo(f"{name:>12}: {len(specs)} runs in {wall:.1f} s" + (f" ({start:.1f} s of it Ray's start)"
                                                               if "ray" in kw else ""))
    ref_dir, ref_rows = rows["serial"]
    for name, (d, rs) in rows.items():
        diff = max(float(np.abs(_positions(d, s.key) - _positions(ref_dir, s.key)).max()) for s in specs)
        rep["executors"][name]["max_position_difference_m"] = diff
        rep["executors"][name]["rms_identical"] = [r["rms_m"] for r in rs] == [r["rms_m"] for r in ref_rows]
    ex = rep["executors"]
    rep["pool_speedup"] = ex["serial"]["wall_s"] / ex[f"pool of {workers}"]["wall_s"]
    rep["anchor_after"] = machine_anchor()
    # what one run costs and moves, for a plan at scale
    pool_dir, pool_rows = rows[f"pool of {workers}"]
    key = specs[0].key
    rep["per_run"] = {
        "run_wall_s": [r["run_wall_s"] for r in pool_rows], "estimator_wall_s": [r["wall_s"] for r in pool_rows],
        "data_s": [r["data_s"] for r in pool_rows], "worker_peak_rss_mb": [r["peak_rss_mb"] for r in pool_rows],
        "spec_pickle_bytes": len(pickle.dumps(specs[0])), "row_pickle_bytes": len(pickle.dumps(pool_rows[0])),
        "folder_bytes": _size(pool_dir / "runs" / key),
        "report_bytes": _size(pool_dir / "runs" / key / "report.html"),
        "results_parquet_bytes": _size(pool_dir / "results.parquet"),
        "results_csv_bytes": _size(pool_dir / "results.csv"),
    }
    echo(f"pool speedup {rep['pool_speedup']:.2f}x; largest position difference to serial: "
         + ", ".join(f"{n} {e['max_position_difference_m']:.1e} m" for n, e in ex.items())
         + f"; anchor {rep['anchor_before']['update_cpu_p50_ms']:.2f} / "
         f"{rep['anchor_after']['update_cpu_p50_ms']:.2f} ms; "
         f"load {rep['load_before'][0]:.2f} before")
    return rep
