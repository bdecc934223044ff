"""One run of a batch, as a worker makes it: the input built or read, the
variant applied, the estimator run under its time limit, its figures as one
row, and its folder (solutions, run record, report) committed under the
run's content key. Whatever goes wrong is the row's failure, never an
exception to the executor."""

from __future__ import annotations

import functools
import json
import os
import resource
import shutil
import time
from pathlib import Path

import numpy as np

from .plan import RunInput, RunSpec, apply_variant

PLOTLY_JS = "plotly.min.js"   # in the batch folder, shared by the runs' reports
RUNS = "runs"                 # the batch folder's run folders, each named by its content key
ROW = "row.json"


class RunTimeout(Exception):
    """A run past its time limit."""


class _Deadline:
    """A solution sink that stops the run at the first update past its limit
    (a sink sees every update, in the worker's own thread: no signal needed)."""

    def __init__(self, limit_s: float):
        self.limit_s = limit_s
        self.end = time.perf_counter() + limit_s

    def solution(self, sol) -> None:
        if time.perf_counter() > self.end:
            raise RunTimeout(f"over its time limit of {self.limit_s:g} s (stopped at t = {sol.t:.1f} s)")

    def close(self) -> None:
        pass


@functools.lru_cache(maxsize=1)
def _simulated(scenario_json: str, sensors: tuple[str, ...] | None):
    """A worker keeps its last simulation: the variants of one drive simulate it once."""
    from ..sim.scenario import Scenario, simulate
    return simulate(Scenario.model_validate_json(scenario_json), None if sensors is None else list(sensors))


def load_input(inp: RunInput, registry=None):
    """(rig, measurements in arrival order, truth (t, p, R) or None, whether the
    truth is in the rig's frame)."""
    from ..measurement import read_log, sort_by_arrival
    if inp.kind == "scenario":
        sim = _simulated(json.dumps(inp.scenario, sort_keys=True), inp.sim_sensors)
        return sim.rig, sim.measurements, (sim.truth.t, sim.truth.p, sim.truth.R), True
    if inp.kind == "log":
        from ..rig import load_rig
        from ..trajectory_io import read_truth_meta, read_tum
        truth = read_tum(inp.truth) if inp.truth is not None else None
        meta = read_truth_meta(inp.truth) if inp.truth is not None else None
        return (load_rig(inp.rig, registry), sort_by_arrival(read_log(inp.log)), truth,
                meta is None or meta["same_frame"])
    from .. import datasets
    ds = datasets.load(inp.dataset, **inp.options)
    return ds.rig, sort_by_arrival(ds.measurements), (ds.truth.t, ds.truth.p, ds.truth.R), ds.truth.same_frame


def _outage_schedule(rig, outages):
    events = []
    for o in outages:
        cfg = rig.sensor(o.sensor)
        events += [(o.from_s, lambda e, sid=o.sensor: e.remove_sensor(sid)),
                   (o.to_s, lambda e, cfg=cfg: e.add_sensor(cfg))]
    return events


def _pct_ms(x, q) -> float | None:
    return 1e3 * float(np.percentile(x, q)) if len(x) else None


def figures(res, measurements, truth, window, cpu_s: float, same_frame: bool = True) -> dict:
    """The row's figures of a finished run: cost (`cpu_s`: the run's main-thread
    CPU), rejections, integrity, the online position's spread and, with a truth,
    the online solutions' accuracy (inside `window` when given)."""
    est = res.estimator
    cpu, wall = np.array([s.cpu_s for s in res.solutions]), res.update_walls
    span = measurements[-1].t_arrival - measurements[0].t_arrival if measurements else 0.0
    sigma = [float(np.sqrt(np.trace(s.position_cov))) for s in res.solutions]
    row = {"n_readings": len(measurements), "n_updates": len(res.solutions), "data_s": float(span),
           "wall_s": float(res.wall_s), "real_time_factor": float(span / res.wall_s) if res.wall_s > 0 else None,
           "run_cpu_s": float(cpu_s), "update_cpu_p50_ms": _pct_ms(cpu, 50), "update_cpu_p99_ms": _pct_ms(cpu, 99),
           "update_cpu_max_ms": _pct_ms(cpu, 100),
           "update_wall_p50_ms": _pct_ms(wall, 50), "update_wall_p99_ms": _pct_ms(wall, 99),
           "rejections": int(sum(res.rejections.values())),
           "rejections_by_sensor": json.dumps({sid: sum(rej.values()) for sid, (_, rej)
                                               in sorted(res.per_sensor().items()) if rej}),
           "failed_updates": len(est.failed_updates),
           "health": est.health, "health_reason": est.health_reason or None,
           "health_since": est.health_since, "states_in_window": len(est.timeline),
           "position_sigma_median_m": float(np.median(sigma)) if sigma else None}
    if truth is not None and res.solutions:
        row.update(accuracy(*res.online(), truth, window, same_frame))
    return row


def accuracy(t, p, R, C, truth, window=None, same_frame: bool = True) -> dict:
    """Online solutions (arrays) against the truth (t, p, R): in the rig's frame,
    the error figures with NEES and coverage, inside `window` when given; in
    another frame, the RMS after the SE(3) alignment `allsource eval` makes
    (NEES and coverage need the rig's frame). {} when no solution is judged."""
    from ..evaluation.metrics import Reference, error_stats, position_errors
    ref = Reference(*truth)
    keep = (t >= ref.t[0]) & (t <= ref.t[-1])
    if window is not None:
        keep &= (t > window[0]) & (t < window[1])
    if not keep.any():
        return {}
    if not same_frame:
        from ..evaluation.align import ate
        res, _, _ = ate(t[keep], p[keep], ref.t, ref.p, "se3", 0.01)
        return {"aligned_rms_m": res.rms_m}
    st = error_stats(t[keep], p[keep], ref, R[keep], C[keep])
    e = np.abs(position_errors(t[keep], p[keep], ref))
    s = np.sqrt(np.maximum(np.einsum("nii->ni", C[keep]), 0.0))
    cover = st.coverage_3sigma or (None, None, None)
    return {"n_judged": st.n, "rms_m": st.rms_m, "horizontal_rms_m": st.horizontal_rms_m,
            "vertical_rms_m": st.vertical_rms_m, "median_m": st.median_m, "p90_m": st.p90_m,
            "max_m": st.max_m, "rot_rms_deg": st.rot_rms_deg, "nees_mean": st.nees_mean,
            "coverage_e": cover[0], "coverage_n": cover[1], "coverage_u": cover[2],
            "max_axis_error_m": float(e.max()),
            "max_error_over_sigma": float((e / np.where(s > 0, s, np.nan)).max())}


def describe(spec: RunSpec) -> dict:
    """The row's columns that say which run it is."""
    i, v = spec.input, spec.variant
    return {"run": spec.key, "input": i.label, "kind": i.kind, "seed": i.seed, "log": i.log, "rig": i.rig,
            "dataset": i.dataset, "variant": v.label, "overrides": json.dumps(dict(v.overrides)),
            "sensors": None if v.sensors is None else ",".join(v.sensors)}


def _write_folder(folder: Path, res, rig, spec: RunSpec, truth, same_frame: bool) -> None:
    from ..evaluation.run_record import run_record, write_run_record
    from ..trajectory_io import write_solutions_csv, write_tum
    folder.mkdir(parents=True)
    write_solutions_csv(folder / "solutions.csv", res.solutions)
    write_tum(folder / "estimate.tum", *res.smoothed())
    write_run_record(folder / "run.json", run_record(res, rig, batch_run=spec.key, input=spec.input.label,
                                                     variant=spec.variant.label, log_file=spec.input.log,
                                                     rig_file=spec.input.rig, smoother=res.estimator.smoother))
    if truth is not None and same_frame and spec.input.truth is None:   # made here (a simulation, a data set)
        write_tum(folder / "truth.tum", *truth)
    if spec.settings.report and res.solutions:
        from ..evaluation.html_report import write_report
        write_report(folder, truth=spec.input.truth, title=f"{spec.input.label}: {spec.variant.label}",
                     plotly_src=f"../../{PLOTLY_JS}")


def run_one(spec: RunSpec, runs_dir: str | Path) -> dict:
    """Make the run; its row (status ok, failed or timeout, with the reason).
    A finished run's folder appears at runs_dir/<key> whole or not at all."""
    from ..registry import default_registry
    from ..runner import run
    w = time.perf_counter()
    runs_dir = Path(runs_dir)
    row = describe(spec)
    tmp = runs_dir / f".tmp-{spec.key}-{os.getpid()}"
    try:
        registry = default_registry()
        rig, ms, truth, same_frame = load_input(spec.input, registry)
        rig = apply_variant(rig, spec.variant, registry)
        if spec.variant.sensors is not None:
            keep = set(spec.variant.sensors)
            ms = [m for m in ms if m.sensor_id in keep]
        if not ms:
            raise ValueError("no readings to run on")
        c0 = time.thread_time()
        res = run(rig, ms, schedule=_outage_schedule(rig, spec.settings.outages),
                  smoother=spec.settings.smoother, sinks=[_Deadline(spec.settings.time_limit_s)])
        row.update(figures(res, ms, truth, spec.settings.window_s, time.thread_time() - c0, same_frame))
        row.update(status="ok", failure=None,
                   report=f"{RUNS}/{spec.key}/report.html" if spec.settings.report else None)
        shutil.rmtree(tmp, ignore_errors=True)
        _write_folder(tmp, res, rig, spec, truth, same_frame)
    except RunTimeout as e:
        row.update(status="timeout", failure=str(e))
    except Exception as e:  # noqa: BLE001 - a run's failure is its row, the batch goes on
        row.update(status="failed", failure=f"{type(e).__name__}: {e}")
    row["run_wall_s"] = time.perf_counter() - w
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if row["status"] == "ok":
        (tmp / ROW).write_text(json.dumps(row, allow_nan=True))
        try:
            os.replace(tmp, runs_dir / spec.key)
        except OSError:   # the same run finished elsewhere first
            shutil.rmtree(tmp, ignore_errors=True)
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    return row


def cached_row(spec: RunSpec, runs_dir: str | Path) -> dict | None:
    f = Path(runs_dir) / spec.key / ROW
    try:
        return json.loads(f.read_text())
    except (OSError, ValueError):
        return None


__all__ = ["PLOTLY_JS", "RUNS", "RunTimeout", "accuracy", "cached_row", "describe", "figures", "load_input", "run_one"]
