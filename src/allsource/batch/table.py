"""The results table of a batch: a row per run, Parquet and CSV (pyarrow)."""

from __future__ import annotations

import math
from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

# the columns, in order; a run without a truth has no accuracy figures (null)
COLUMNS = {
    "run": pa.string(), "input": pa.string(), "kind": pa.string(), "seed": pa.int64(), "log": pa.string(),
    "rig": pa.string(), "dataset": pa.string(), "variant": pa.string(), "overrides": pa.string(),
    "sensors": pa.string(), "status": pa.string(), "failure": pa.string(),
    "rms_m": pa.float64(), "horizontal_rms_m": pa.float64(), "vertical_rms_m": pa.float64(),
    "median_m": pa.float64(), "p90_m": pa.float64(), "max_m": pa.float64(), "rot_rms_deg": pa.float64(),
    "n_judged": pa.int64(), "nees_mean": pa.float64(), "coverage_e": pa.float64(), "coverage_n": pa.float64(),
    "coverage_u": pa.float64(), "max_axis_error_m": pa.float64(), "max_error_over_sigma": pa.float64(),
    "aligned_rms_m": pa.float64(), "position_sigma_median_m": pa.float64(),
    "health": pa.string(), "health_reason": pa.string(), "health_since": pa.float64(),
    "rejections": pa.int64(), "rejections_by_sensor": pa.string(), "failed_updates": pa.int64(),
    "n_readings": pa.int64(), "n_updates": pa.int64(),
    "data_s": pa.float64(), "wall_s": pa.float64(), "real_time_factor": pa.float64(), "run_cpu_s": pa.float64(),
    "update_cpu_p50_ms": pa.float64(), "update_cpu_p99_ms": pa.float64(), "update_cpu_max_ms": pa.float64(),
    "update_wall_p50_ms": pa.float64(), "update_wall_p99_ms": pa.float64(),
    "states_in_window": pa.int64(), "run_wall_s": pa.float64(), "peak_rss_mb": pa.float64(), "report": pa.string(),
}
SCHEMA = pa.schema(list(COLUMNS.items()))


def _cell(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def to_arrow(rows: list[dict]) -> pa.Table:
    return pa.Table.from_pylist([{k: _cell(r.get(k)) for k in COLUMNS} for r in rows], schema=SCHEMA)


def write_table(rows: list[dict], out_dir: str | Path) -> tuple[Path, Path]:
    out = Path(out_dir)
    table = to_arrow(rows)
    pq.write_table(table, out / "results.parquet")
    pacsv.write_csv(table, out / "results.csv")
    return out / "results.parquet", out / "results.csv"


def read_table(path: str | Path) -> list[dict]:
    return pq.read_table(path).to_pylist()


__all__ = ["COLUMNS", "SCHEMA", "read_table", "to_arrow", "write_table"]
