"""Camera experiments on the `cameras` scenario (paper Fig. 8):
IMU alone, IMU + three cameras without and with maturity-based selection.

    python -m allsource.experiments.features --duration 180 --out out/features

prints the 3D RMS of the real-time (1 Hz) solution and the per-update
inference time (CPU seconds of each periodic update) of each run, and writes the Fig. 8 plot and a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ..core.estimator import Estimator
from ..evaluation.metrics import Reference, error_stats
from ..sim.scenario import load_scenario, simulate


def _set_selection(sc, enabled: bool, cap: int | None = None):
    sensors = []
    for s in sc.sensors:
        if s.type in ("camera", "stereo_camera"):
            params = dict(s.params)
            sel = dict(params.get("selection", {}))
            sel["enabled"] = enabled
            if cap is not None:
                sel["max_stage1"] = cap
            params["selection"] = sel
            s = s.model_copy(update={"params": params})
        sensors.append(s)
    return sc.model_copy(update={"sensors": sensors})


class _CpuTimedEstimator(Estimator):
    """Records the CPU time of each periodic update: on a shared machine the
    wall time of an update also counts the other processes."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.cpu_s: list[float] = []

    def _tick(self, *a, **k):
        t0 = time.process_time()
        sol = super()._tick(*a, **k)
        if sol is not None:
            self.cpu_s.append(time.process_time() - t0)
        return sol


def run_one(sc, sensors=None) -> dict:
    res = simulate(sc, sensors)
    est = _CpuTimedEstimator(res.rig)
    t0 = time.perf_counter()
    sols = [s for s in est.run(res.measurements) if s is not None]
    wall = time.perf_counter() - t0
    ref = Reference.from_truth(res.truth)
    t = np.array([s.t for s in sols])
    p = np.array([s.pose.translation() for s in sols])
    st = error_stats(t, p, ref)
    w = np.array(est.cpu_s[:len(sols)]) if len(est.cpu_s) >= len(sols) else np.array([s.wall_s for s in sols])
    cams = {sid: pl for sid, pl in est.plugins.items() if hasattr(pl, "frame_log")}
    return {"rms_m": st.rms_m, "p90_m": st.p90_m, "max_m": st.max_m, "run_s": wall,
            "update_mean_s": float(w.mean()), "update_max_s": float(w.max()),
            "t_update": np.array([s.t_update for s in sols]), "wall": w,
            "frames": {sid: pl.frame_log for sid, pl in cams.items()},
            "stages": {sid: dict(pl.engine.stage_counts) for sid, pl in cams.items()},
            "n_measurements": len(res.measurements), "rejections": dict(est.rejections)}


def run(duration: float = 180.0, cap: int = 100, out: str | Path | None = None,
        scenario: str = "cameras") -> dict:
    from ..evaluation.vision_plots import plot_feature_selection
    sc = load_scenario(scenario)
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": duration})})
    imu_id = next(s.id for s in sc.sensors if s.type == "imu")
    runs = {"IMU alone": run_one(sc, [imu_id]),
            "IMU + cameras, no selection": run_one(_set_selection(sc, False)),
            f"IMU + cameras, selection (cap {cap})": run_one(_set_selection(sc, True, cap))}
    summary = {k: {kk: v for kk, v in r.items() if kk in ("rms_m", "p90_m", "max_m", "run_s",
                                                         "update_mean_s", "update_max_s",
                                                         "stages", "n_measurements")}
               for k, r in runs.items()}
    no_sel, sel = runs["IMU + cameras, no selection"], runs[f"IMU + cameras, selection (cap {cap})"]
    summary["time_ratio_selection_over_none"] = sel["update_mean_s"] / no_sel["update_mean_s"]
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
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        plot_feature_selection(out / "fig8_features.png", fr[cam],
                               {"no selection": (no_sel["t_update"], no_sel["wall"]),
                                "selection": (sel["t_update"], sel["wall"])}, camera=cam,
                               rms={"no selection": no_sel["rms_m"], "selection": sel["rms_m"]})
        (out / "features.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=180.0)
    ap.add_argument("--cap", type=int, default=100)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    print(json.dumps(run(a.duration, a.cap, a.out), indent=2))


if __name__ == "__main__":
    main()
