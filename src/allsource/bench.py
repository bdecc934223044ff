"""`allsource bench`: measured, not guessed. Times are compared as ratios
within one run because the machine is shared and noisy."""

from __future__ import annotations

import platform
import resource
import time

import gtsam
import numpy as np

from .runner import run
from .sim.delivery import with_latency
from .sim.scenario import load_scenario, simulate


def replay_gtsam(records, params: gtsam.ISAM2Params) -> float:
    """Wall time of feeding exactly the recorded factor graphs, values and
    removals to a bare iSAM2: the GTSAM-only cost of the same run."""
    isam = gtsam.ISAM2(params)
    t0 = time.perf_counter()
    for r in records:
        isam.update(r.graph, r.values, r.removed)
    return time.perf_counter() - t0


def _max_diff(a, b) -> float:
    ta = {round(t, 6): p for t, p in zip(*a[:2])}
    d = [np.linalg.norm(ta[round(t, 6)] - p) for t, p in zip(*b[:2]) if round(t, 6) in ta]
    return float(max(d)) if d else float("nan")


def _batch(res):
    tr = res.estimator.trajectory(batch=True)
    return np.array([x[0] for x in tr]), np.array([x[1].translation() for x in tr])


def run_bench(scenario: str = "demo", sensors: list[str] | None = None, latency_s: float = 2.0,
              seed: int = 1, duration_s: float | None = None) -> dict:
    sc = load_scenario(scenario)
    if duration_s is not None:
        sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": duration_s})})
    sim = simulate(sc, sensors)
    duration = sim.truth.duration

    res = run(sim.rig, sim.measurements, record=True)
    walls = res.update_walls
    gtsam_only = replay_gtsam(res.estimator.records, res.estimator.isam_params)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    rig_in, ms_in = with_latency(sim.rig, sim.measurements, latency_s, seed, delayed=False)
    rig_d, ms_d = with_latency(sim.rig, sim.measurements, latency_s, seed, delayed=True)
    r_in = run(rig_in, ms_in)
    r_d = run(rig_d, ms_d)

    return {
        "scenario": sc.name,
        "sensors": [s.id for s in sim.rig.sensors],
        "duration_s": duration,
        "distance_km": sim.truth.distance() / 1000,
        "measurements": len(sim.measurements),
        "states": len(res.estimator.timeline),
        "updates": len(walls),
        "update_latency_ms": {"p50": 1e3 * float(np.percentile(walls, 50)),
                              "p99": 1e3 * float(np.percentile(walls, 99)),
                              "max": 1e3 * float(walls.max())},
        "run_time_s": res.wall_s,
        "real_time_factor": duration / res.wall_s,
        "peak_rss_mb": peak_mb,
        "gtsam_only_time_s": gtsam_only,
        "overhead_ratio": res.wall_s / gtsam_only,
        "delayed": {
            "max_latency_s": latency_s,
            "in_order_time_s": r_in.wall_s,
            "delayed_time_s": r_d.wall_s,
            "delayed_over_in_order": r_d.wall_s / r_in.wall_s,
            "max_trajectory_difference_m": _max_diff(_batch(r_in), _batch(r_d)),
        },
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "notes": ("overhead_ratio = our whole-run time / time of a bare gtsam.ISAM2 fed the same recorded "
                  "graphs (factor construction, preintegration and bookkeeping are ours); peak_rss_mb is the "
                  "process's peak resident memory (includes the simulation)"),
    }
