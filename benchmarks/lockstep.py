"""Two rigs fed the same stream in lockstep (`allsource bench --lockstep`).

Each reading goes to one estimator and then to the other, the order swapped at every
reading, so both rigs' updates are timed at the same moment of the machine's speed. On a
shared machine whose speed moves 2x within a run, a ratio taken this way holds where two
runs one after the other, or one process alternating whole runs, do not. The two
estimators share the process's caches, so their absolute times are above a bench's own.
"""

from __future__ import annotations

import time

import numpy as np

from allsource.estimator import Estimator
from allsource.evaluation.metrics import Reference, error_stats
from allsource.rig import EstimatorConfig
from allsource.runner import log_out_of_collector
from allsource.sim.scenario import simulate

from .bench import _scenario, _stats_ms, _with_smoother
from .bench_raw import machine_anchor


def variant_rig(rig, overrides: dict):
    """The rig with these estimator settings (validated as the rig's own would be)."""
    if not isinstance(overrides, dict) or not overrides:
        raise ValueError("--lockstep takes a JSON object of estimator settings, e.g. '{\"factorization\": \"QR\"}'")
    cfg = EstimatorConfig.model_validate({**rig.estimator.model_dump(), **overrides})
    return rig.model_copy(update={"estimator": cfg})


def _figures(est: Estimator, cpu_s: float, duration_s: float, ref: Reference) -> dict:
    sols = est.solutions
    cpu = np.array([s.cpu_s for s in sols])
    st = error_stats([s.t for s in sols], [s.pose.translation() for s in sols], ref)
    return {"update_cpu_ms": _stats_ms(cpu),
            "run_cpu_s": cpu_s, "real_time_factor_cpu": duration_s / cpu_s, "updates": len(sols),
            "online_rms_m": st.rms_m, "failed_updates": len(est.failed_updates),
            "factorization_fallbacks": est.factorization_fallbacks}, cpu


def run_lockstep(scenario: str, duration_s: float | None, seed: int | None, sensors: list[str] | None,
                 overrides: dict, echo=print) -> dict:
    sc = _scenario(scenario, duration_s, seed)
    sim = simulate(sc, sensors)
    ref = Reference.from_truth(sim.truth)
    base = _with_smoother(sim.rig, "fixed_lag")
    rigs = {"base": base, "variant": variant_rig(base, overrides)}
    anchor_before = machine_anchor(300)
    ests = {k: Estimator(r) for k, r in rigs.items()}
    cpu = {k: 0.0 for k in ests}
    order = [("base", "variant"), ("variant", "base")]
    clock = time.thread_time
    echo(f"lockstep: {sc.route.duration_s:g} s of {scenario}, the rig against {overrides}")
    with log_out_of_collector():
        for i, m in enumerate(sim.measurements):
            for k in order[i % 2]:
                c = clock()
                ests[k].process(m)
                cpu[k] += clock() - c
        for k in ests:
            c = clock()
            ests[k].finish()
            cpu[k] += clock() - c
    anchor_after = machine_anchor(300)
    runs, per_update = {}, {}
    for k, est in ests.items():
        runs[k], per_update[k] = _figures(est, cpu[k], float(sc.route.duration_s), ref)
    b, v = runs["base"], runs["variant"]
    n = min(len(per_update["base"]), len(per_update["variant"]))
    ratio = {"update_cpu_p50": v["update_cpu_ms"]["p50"] / b["update_cpu_ms"]["p50"],
             "update_cpu_p99": v["update_cpu_ms"]["p99"] / b["update_cpu_ms"]["p99"],
             "run_cpu": v["run_cpu_s"] / b["run_cpu_s"],
             "online_rms": v["online_rms_m"] / b["online_rms_m"],
             # update by update: the same update of both rigs, timed moments apart
             "update_cpu_median_of_pairs": float(np.median(per_update["variant"][:n] / per_update["base"][:n]))}
    for k, r in runs.items():
        u = r["update_cpu_ms"]
        echo(f"  {k}: update CPU p50/p99 {u['p50']:.2f}/{u['p99']:.2f} ms, run CPU {r['run_cpu_s']:.2f} s, "
             f"RMS {r['online_rms_m']:.4f} m, failed updates {r['failed_updates']}, "
             f"fallbacks to QR {r['factorization_fallbacks']}")
    echo(f"  variant / base: p50 {ratio['update_cpu_p50']:.3f}, p99 {ratio['update_cpu_p99']:.3f}, "
         f"run CPU {ratio['run_cpu']:.3f}, RMS {ratio['online_rms']:.4f}")
    return {"scenario": scenario, "seed": sc.seed, "duration_s": float(sc.route.duration_s), "sensors": sensors,
            "overrides": overrides, "runs": runs, "ratio": ratio,
            "machine": {"anchor_before": anchor_before, "anchor_after": anchor_after}}
