"""Camera experiments on the `cameras` scenario (paper Fig. 8):
IMU alone, IMU + three cameras without and with maturity-based selection.

    allsource experiment features --duration 180 --out out/features
    allsource experiment features --duration 420 --seeds 11,12,13 --out out/features

    allsource experiment features --seeds 12,13 --out DIR --selection min_mature=40
    allsource experiment features --seeds 12,13 --out DIR --tracker tracks_moving=150

prints the 3D RMS of the real-time (1 Hz) solution and the per-update time
(CPU seconds of each periodic update, and of its iSAM2 commit alone: the
inference proper) of each run, and writes the Fig. 8 plot and a JSON summary.
`--selection` sets the selection run's settings beside the cap, `--tracker`
the simulated cameras' (both NAME=VALUE, repeatable, checked before any run).
With --seeds, each seed (one draw of the route, its stops and every noise)
runs in <out>/seed_<n>/, and the ratios are judged over the seeds: within a
seed the two runs share the route and the machine's state, so each seed gives
one RMS ratio and one time ratio, and their means are the figures. A seed
whose features.json was written by the same code for the same settings is
read back, not run again (seeds may be run in parallel processes, then
aggregated by one more call with all of them).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import yaml
from pydantic import ValidationError

from allsource.estimator import Estimator
from allsource.evaluation.metrics import Reference, error_stats
from allsource.rig import RigError
from allsource.sensors.camera_sim import TRUTH_SETTINGS
from allsource.sim.scenario import simulate
from allsource.vision.selection import SelectionParams
from .seeds import load_draw


def _set_selection(sc, enabled: bool, cap: int | None = None, overrides: dict | None = None):
    sensors = []
    for s in sc.sensors:
        if s.type in ("camera", "stereo_camera"):
            params = dict(s.params)
            sel = {**params.get("selection", {}), **(overrides or {})}
            sel["enabled"] = enabled
            if cap is not None:
                sel["max_stage1"] = cap
            params["selection"] = sel
            s = s.model_copy(update={"params": params})
        sensors.append(s)
    return sc.model_copy(update={"sensors": sensors})


def _set_tracker(sc, settings: dict | None):
    """The simulated cameras' `sim.truth` settings (e.g. tracks_moving), for all runs."""
    if not settings:
        return sc
    sensors = [s.model_copy(update={"sim": s.sim.model_copy(update={"truth": {**s.sim.truth, **settings}})})
               if s.type in ("camera", "stereo_camera") else s for s in sc.sensors]
    return sc.model_copy(update={"sensors": sensors})


class _CpuTimedEstimator(Estimator):
    """Records the CPU time of each periodic update (on a shared machine the
    wall time of an update also counts the other processes), and of its iSAM2
    commit alone, with the window's refresh after it: the inference proper,
    without the cameras' own work (selection, triangulation, factor building)
    and the solution's readout."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.cpu_s: list[float] = []
        self.isam_cpu_s: list[float] = []
        self._isam_s = 0.0
        commit, after, tick = self.solver.commit, self.solver.after_solution, self.scheduler.tick

        def timed(f):
            def g(*a, **k):
                t0 = time.process_time()
                try:
                    return f(*a, **k)
                finally:
                    self._isam_s += time.process_time() - t0
            return g

        def timed_tick(*a, **k):
            self._isam_s = 0.0
            t0 = time.process_time()
            sol = tick(*a, **k)
            if sol is not None:
                self.cpu_s.append(time.process_time() - t0)
                self.isam_cpu_s.append(self._isam_s)
            return sol

        # the stages' own entry points: the scheduler ticks, the solver commits and refreshes
        # its window after the solution (a tick's time holds both)
        self.solver.commit, self.solver.after_solution = timed(commit), timed(after)
        self.scheduler.tick = timed_tick


def run_one(sc, sensors=None, label: str = "run") -> dict:
    from allsource.progress import progress_bar, reporting
    res = simulate(sc, sensors)
    est = _CpuTimedEstimator(res.rig)
    t0 = time.perf_counter()
    with progress_bar(f"seed {sc.seed}: {label}", float(res.truth.t[-1])) as bar:
        sols = [s for s in est.run(reporting(res.measurements, bar)) if s is not None]
    wall = time.perf_counter() - t0
    ref = Reference.from_truth(res.truth)
    t = np.array([s.t for s in sols])
    p = np.array([s.pose.translation() for s in sols])
    st = error_stats(t, p, ref)
    w = np.array(est.cpu_s[:len(sols)]) if len(est.cpu_s) >= len(sols) else np.array([s.wall_s for s in sols])
    cams = {sid: pl for sid, pl in est.plugins.items() if hasattr(pl, "frame_log")}
    return {"rms_m": st.rms_m, "p90_m": st.p90_m, "max_m": st.max_m, "run_s": wall,
            "update_mean_s": float(w.mean()), "update_max_s": float(w.max()),
            "isam_mean_s": float(np.mean(est.isam_cpu_s[:len(sols)])) if est.isam_cpu_s else float("nan"),
            "t_update": np.array([s.t_update for s in sols]), "wall": w,
            "frames": {sid: pl.frame_log for sid, pl in cams.items()},
            "stages": {sid: dict(pl.engine.stage_counts) for sid, pl in cams.items()},
            "n_measurements": len(res.measurements), "rejections": dict(est.rejections)}


_NO_SEL, _SEL = "IMU + cameras, no selection", "IMU + cameras, selection (cap {cap})"


def _fingerprint(sc, cap: int, selection: dict | None = None) -> str:
    import inspect

    from allsource.selection.replay import RunCache
    # the settings, the package code a run executes (RunCache), and the part of this module
    # that makes a seed's figures (not its aggregation or printing)
    own = "".join(inspect.getsource(f) for f in (_set_selection, _set_tracker, _CpuTimedEstimator, run_one, run))
    return RunCache.fingerprint_of(sc.model_dump_json(), cap, json.dumps(selection or {}, sort_keys=True), own)


def run(duration: float = 180.0, cap: int = 100, out: str | Path | None = None,
        scenario: str = "cameras", seed: int | None = None, reuse: bool = False,
        selection: dict | None = None, tracker: dict | None = None) -> dict:
    """The three runs on one draw (the scenario's seed unless `seed`). With
    `reuse`, a features.json in `out` made by this code for these settings is
    returned instead of running again. `selection`: settings of the selection
    run's SelectionParams beside the cap; `tracker`: the simulated cameras'
    sim.truth settings, for every run."""
    from allsource.evaluation.vision_plots import plot_feature_selection
    sc = _set_tracker(load_draw(scenario, duration, seed), tracker)
    fp = _fingerprint(sc, cap, selection)
    if reuse and out is not None and (Path(out) / "features.json").exists():
        old = json.loads((Path(out) / "features.json").read_text())
        if old.get("fingerprint") == fp:
            return old
    imu_id = next(s.id for s in sc.sensors if s.type == "imu")
    runs = {"IMU alone": run_one(sc, [imu_id], label="IMU alone"),
            _NO_SEL: run_one(_set_selection(sc, False), label="no selection"),
            _SEL.format(cap=cap): run_one(_set_selection(sc, True, cap, selection), label="selection")}
    summary = {k: {kk: v for kk, v in r.items() if kk in ("rms_m", "p90_m", "max_m", "run_s",
                                                         "update_mean_s", "update_max_s", "isam_mean_s",
                                                         "stages", "n_measurements")}
               for k, r in runs.items()}
    no_sel, sel = runs[_NO_SEL], runs[_SEL.format(cap=cap)]
    summary["time_ratio_selection_over_none"] = sel["update_mean_s"] / no_sel["update_mean_s"]
    summary["isam_time_ratio_selection_over_none"] = sel["isam_mean_s"] / no_sel["isam_mean_s"]
    summary["rms_ratio_selection_over_none"] = sel["rms_m"] / no_sel["rms_m"]
    # the updates whose frames had more features than the cap in some camera (stops and the
    # seconds after them): where the selection has something to cut
    busy = set()
    for log in sel["frames"].values():
        for f in log:
            if f.available > cap:
                busy.add(int(np.ceil(f.t - 1e-9)))
    def mean_busy(r):
        m = [w for t, w in zip(r["t_update"], r["wall"]) if int(round(t)) in busy]
        return float(np.mean(m)) if m else float("nan")
    summary["updates_over_cap"] = len(busy)
    summary["time_ratio_over_cap_updates"] = mean_busy(sel) / mean_busy(no_sel)
    fr = sel["frames"]
    cam = next(iter(fr))
    summary["front_camera_max_available"] = max(f.available for f in fr[cam])
    summary["front_camera_max_selected"] = max(f.selected for f in fr[cam])
    summary["seed"] = sc.seed
    summary["selection_settings"] = selection or {}
    summary["tracker_settings"] = tracker or {}
    summary["duration_s"] = duration
    summary["fingerprint"] = fp
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        plot_feature_selection(out / "fig8_features.png", fr[cam],
                               {"no selection": (no_sel["t_update"], no_sel["wall"]),
                                "selection": (sel["t_update"], sel["wall"])}, camera=cam,
                               rms={"no selection": no_sel["rms_m"], "selection": sel["rms_m"]})
        (out / "features.json").write_text(json.dumps(summary, indent=2))
    return summary


def aggregate(results: dict[int, dict], cap: int = 100) -> dict:
    """{seed: run() summary} -> per-seed RMS and time ratios, their means and
    the must-show checks (time ratio <= 0.5 and RMS ratio <= 1.05) on the means."""
    if not results:
        raise ValueError("no seeds to aggregate")
    sel_key = _SEL.format(cap=cap)
    rows = []
    for s in sorted(results):
        r = results[s]
        rows.append({"seed": s, "imu_rms_m": r["IMU alone"]["rms_m"], "no_selection_rms_m": r[_NO_SEL]["rms_m"],
                     "selection_rms_m": r[sel_key]["rms_m"],
                     "rms_ratio": r["rms_ratio_selection_over_none"],
                     "time_ratio": r["time_ratio_selection_over_none"],
                     "isam_time_ratio": r.get("isam_time_ratio_selection_over_none", float("nan")),
                     "time_ratio_over_cap_updates": r["time_ratio_over_cap_updates"],
                     "updates_over_cap": r["updates_over_cap"]})
    mean = {k: float(np.mean([row[k] for row in rows])) for k in rows[0] if k != "seed"}
    sem = {k: float(np.std([row[k] for row in rows], ddof=1) / np.sqrt(len(rows))) if len(rows) > 1
           else float("nan") for k in ("rms_ratio", "time_ratio", "isam_time_ratio")}
    checks = {"seeds": [row["seed"] for row in rows],
              "time_ratio_at_most_half": mean["time_ratio"] <= 0.5,
              "rms_at_most_5_percent_higher": mean["rms_ratio"] <= 1.05,
              "seeds_meeting_both": sum(row["time_ratio"] <= 0.5 and row["rms_ratio"] <= 1.05 for row in rows)}
    return {"per_seed": rows, "mean": mean, "standard_error": sem, "checks": checks}


def format_aggregate(agg: dict) -> str:
    lines = [f"{'seed':>6}  {'IMU RMS':>8}  {'no sel.':>8}  {'sel.':>8}  {'RMS ratio':>9}  {'time ratio':>10}  "
             f"{'iSAM2 ratio':>11}  {'over-cap updates: n, ratio':>26}"]
    fmt = lambda lab, r: (f"{lab:>6}  {r['imu_rms_m']:>8.2f}  {r['no_selection_rms_m']:>8.3f}  "  # noqa: E731
                          f"{r['selection_rms_m']:>8.3f}  {r['rms_ratio']:>9.3f}  {r['time_ratio']:>10.3f}  "
                          f"{r['isam_time_ratio']:>11.3f}  "
                          f"{r['updates_over_cap']:>19.0f}, {r['time_ratio_over_cap_updates']:.2f}")
    for r in agg["per_seed"]:
        lines.append(fmt(r["seed"], r))
    lines.append(fmt("mean", agg["mean"]))
    se, c = agg["standard_error"], agg["checks"]
    lines += [f"standard error of the mean: RMS ratio {se['rms_ratio']:.3f}, time ratio {se['time_ratio']:.3f}",
              f"mean time ratio <= 0.5: {c['time_ratio_at_most_half']}; mean RMS ratio <= 1.05: "
              f"{c['rms_at_most_5_percent_higher']}; seeds meeting both: {c['seeds_meeting_both']} of "
              f"{len(c['seeds'])}"]
    return "\n".join(lines)


def run_seeds(duration: float, seeds: list[int], cap: int = 100, out: str | Path = "out/features",
              scenario: str = "cameras", echo=print, selection: dict | None = None,
              tracker: dict | None = None) -> dict:
    from .seeds import run_over_seeds
    return run_over_seeds(out, seeds, lambda d, s: run(duration, cap, d, scenario, s, reuse=True,
                                                       selection=selection, tracker=tracker),
                          lambda res: aggregate(res, cap), format_aggregate, "features", echo)


def check_settings(scenario: str, selection_items: list[str], tracker_items: list[str],
                   seeds: list[int] | None, out) -> tuple[dict, dict]:
    """The experiment's settings, checked before any run (ValueError names the problem)."""
    try:
        load_draw(scenario)
    except RigError as e:   # an unknown name or a malformed file
        raise ValueError(str(e)) from None
    selection = _settings(selection_items, "--selection")
    if {"enabled", "max_stage1"} & set(selection):
        raise ValueError("--selection cannot set enabled or max_stage1: the runs are with and without "
                         "selection, and the cap is --cap")
    try:
        SelectionParams.model_validate(selection)
    except ValidationError as e:
        raise ValueError(f"--selection: {e}") from None
    tracker = _settings(tracker_items, "--tracker")
    if set(tracker) - set(TRUTH_SETTINGS):
        raise ValueError(f"--tracker: unknown settings {sorted(set(tracker) - set(TRUTH_SETTINGS))} "
                         f"(known: {', '.join(TRUTH_SETTINGS)})")
    bad = [k for k, v in tracker.items() if isinstance(v, bool) or not isinstance(v, (int, float))
           or not np.isfinite(v) or v < 0]
    if bad:
        raise ValueError(f"--tracker: {', '.join(bad)} must be a non-negative number")
    if seeds is not None and out is None:
        raise ValueError("--seeds needs --out (each seed's runs are kept there)")
    return selection, tracker


def _settings(items: list[str], flag: str) -> dict:
    """NAME=VALUE strings -> {name: value}, values read as YAML scalars (40, 0.5, null)."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"{flag} {item!r}: expected NAME=VALUE")
        out[name.strip()] = yaml.safe_load(value)
    return out


