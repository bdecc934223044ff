"""`allsource bench --sweep lag`: online accuracy and per-update cost across
fixed-lag window lengths, for a scenario or a user's rig and log.

Each lag is one fixed-lag run of the same readings in this process (bench.py's
`timed_run`), the lags in increasing order, the machine anchor timed before and
after each run so that their costs can be read on one scale although the
machine's speed drifts. A lag the rig cannot use (shorter than its largest
latency + state_interval_s + one output period) is reported as refused, with
the estimator's reason.

The recommendation is a rule applied to the numbers, stated in the JSON: the
shortest lag whose online RMS (with a truth) or position spread (without) is
within RMS_TOLERANCE of the longest lag's. Under the fixed lag the newest
state's estimate loses little by a shorter window (marginalization keeps what
the older states said), so the rule mostly trades cost against what a longer
window adds: room for late readings, relinearization of older states, camera
tracks; it is a suggestion to check, not a proof.
"""

from __future__ import annotations

import numpy as np

from allsource.estimator import Estimator

from .bench import _stats_ms, timed_run
from .bench_raw import machine_anchor

DEFAULT_LAGS = (2.0, 5.0, 10.0, 20.0, 30.0)
RMS_TOLERANCE = 0.02
QUIET_ANCHOR_MS = 0.525   # the anchor's p50 on a quiet machine (0.50-0.55 ms): "scaled" figures are x this / anchor


def rule(with_truth: bool) -> str:
    what = "online RMS against the truth" if with_truth else "median 1-sigma position spread (no truth)"
    return (f"the shortest lag that ran without a failed update whose {what} is within "
            f"{100 * RMS_TOLERANCE:g} % of that of the longest such lag; cost_ratio: its scaled per-update "
            "CPU p50 over the longest lag's (cost_ratio_p99, run_cpu_ratio: the same for the p99 and the "
            "whole run's CPU)")


def parse_lags(text: str | None) -> list[float]:
    """'2,5,10' -> [2.0, 5.0, 10.0] (sorted, each once); ValueError on anything else."""
    if not text:
        return list(DEFAULT_LAGS)
    try:
        lags = sorted({float(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise ValueError(f"--lags must be comma-separated seconds, e.g. 2,5,10,30 (got {text!r})") from None
    if not lags or not all(np.isfinite(lags)) or lags[0] <= 0:
        raise ValueError(f"--lags must be positive seconds, e.g. 2,5,10,30 (got {text!r})")
    return lags


def with_lag(rig, lag_s: float):
    return rig.model_copy(update={"estimator": rig.estimator.model_copy(update={"lag_s": float(lag_s)})})


def _online_stats(sols, ref, aligned: bool) -> dict:
    """Online error figures against the reference: in the rig's frame, RMS, NEES and
    3-sigma coverage; in another frame (`aligned`), the RMS after the SE(3) alignment
    `allsource eval` makes, without the covariance figures."""
    t = np.array([s.t for s in sols])
    p = np.array([s.pose.translation() for s in sols])
    if aligned:
        from allsource.evaluation.align import ate
        res, _, _ = ate(t, p, ref.t, ref.p, "se3", 0.01)
        return {"online_rms_m": res.rms_m, "rms_after": "se3 alignment (the truth is in another frame)"}
    from allsource.evaluation.metrics import error_stats
    st = error_stats(t, p, ref, None, [s.position_cov for s in sols])
    return {"online_rms_m": st.rms_m, "online_nees": st.nees_mean, "coverage_3sigma": list(st.coverage_3sigma)}


def _positions(sols) -> dict:
    return {round(float(s.t), 6): s.pose.translation() for s in sols}


def run_lag(rig, measurements, lag_s: float, ref=None, aligned: bool = False) -> tuple[dict, dict]:
    """One lag: its figures, and its online positions by time (empty when refused)."""
    rig = with_lag(rig, lag_s)
    try:   # the estimator refuses a lag shorter than the rig needs when it is built
        Estimator(rig, smoother="fixed_lag")
    except ValueError as e:
        return {"lag_s": lag_s, "refused": str(e)}, {}
    anchor_before = machine_anchor()["update_cpu_p50_ms"]
    r = timed_run(rig, measurements, "fixed_lag")
    anchor_after = machine_anchor()["update_cpu_p50_ms"]
    est = r["estimator"]
    sols = est.solutions
    span = float(measurements[-1].t_arrival - measurements[0].t_arrival)
    anchor = 0.5 * (anchor_before + anchor_after)
    cpu = _stats_ms(r["cpu"])
    sigma = [float(np.sqrt(np.trace(s.position_cov))) for s in sols]
    scale = QUIET_ANCHOR_MS / anchor
    entry = {"lag_s": lag_s, "refused": None,
             "update_cpu_ms": cpu, "update_cpu_ms_scaled": {k: v * scale for k, v in cpu.items()},
             "anchor_ms": [anchor_before, anchor_after],
             "run_cpu_s": r["cpu_s"], "run_cpu_s_scaled": r["cpu_s"] * scale, "run_wall_s": r["wall_s"],
             "real_time_factor": span / r["wall_s"] if r["wall_s"] > 0 else None,
             "updates": len(r["cpu"]), "states_in_window": len(est.timeline),
             "failed_updates": len(est.failed_updates), "health": est.health,
             "position_sigma_m_median": float(np.median(sigma)) if sigma else None}
    if ref is not None and sols:
        entry.update(_online_stats(sols, ref, aligned))
    return entry, _positions(sols)


def recommend(entries: list[dict], with_truth: bool) -> dict:
    """The rule (`rule`) applied to the entries of a sweep."""
    key = "online_rms_m" if with_truth else "position_sigma_m_median"
    ran = [e for e in entries if e["refused"] is None and not e["failed_updates"]
           and e.get(key) is not None and np.isfinite(e[key])]
    if not ran:
        return {"rule": rule(with_truth), "lag_s": None, "reason": "no lag ran without a failed update"}
    longest = max(ran, key=lambda e: e["lag_s"])
    pick = min((e for e in ran if e[key] <= (1 + RMS_TOLERANCE) * longest[key]), key=lambda e: e["lag_s"])
    return {"rule": rule(with_truth), "criterion": key, "lag_s": pick["lag_s"], "longest_lag_s": longest["lag_s"],
            "value": pick[key], "longest_value": longest[key], "value_ratio": pick[key] / longest[key],
            "cost_ratio": _ratio(pick["update_cpu_ms_scaled"].get("p50"), longest["update_cpu_ms_scaled"].get("p50")),
            "cost_ratio_p99": _ratio(pick["update_cpu_ms_scaled"].get("p99"),
                                     longest["update_cpu_ms_scaled"].get("p99")),
            "run_cpu_ratio": _ratio(pick["run_cpu_s_scaled"], longest["run_cpu_s_scaled"])}


def _ratio(a, b):
    return a / b if a is not None and b else None


def scenario_inputs(name: str, sensors=None, duration_s=None, seed=None):
    """A scenario's rig, readings and truth (a built-in name or a YAML file)."""
    from allsource.evaluation.metrics import Reference
    from allsource.sim.scenario import simulate
    from .bench import _scenario
    sc = _scenario(name, duration_s, seed)
    sim = simulate(sc, sensors)
    return (sim.rig, sim.measurements, Reference.from_truth(sim.truth), False,
            {"scenario": sc.name, "seed": sc.seed, "duration_s": sim.truth.duration,
             "sensors": [s.id for s in sim.rig.sensors]})


def log_inputs(rig_path, log_path, truth_path=None):
    """A user's rig and log, read as `allsource run` reads them, and a truth in a
    format `allsource eval` reads (TUM, its truth.json saying the frame), or None.
    Raises RigError, LogFormatError, OSError or ValueError with the file's problem."""
    from allsource.measurement import read_log, sort_by_arrival
    from allsource.registry import default_registry
    from allsource.rig import load_rig
    rig = load_rig(rig_path, default_registry())
    ms = sort_by_arrival(read_log(log_path))
    if not ms:
        raise ValueError(f"{log_path}: the log has no readings")
    ref, aligned = None, False
    if truth_path is not None:
        from allsource.evaluation.metrics import Reference
        from allsource.trajectory_io import read_truth_meta, read_tum
        ref = Reference(*read_tum(truth_path))
        meta = read_truth_meta(truth_path)
        aligned = meta is not None and not meta["same_frame"]
    return rig, ms, ref, aligned, {"rig": str(rig_path), "log": str(log_path),
                                   "truth": None if truth_path is None else str(truth_path),
                                   "sensors": [s.id for s in rig.sensors]}


def run_sweep(rig, measurements, lags, ref=None, aligned: bool = False, source: dict | None = None,
              echo=None) -> dict:
    """Every lag of `lags` on the same readings, in increasing order."""
    entries, positions = [], {}
    for lag in sorted(lags):
        if echo:
            echo(f"lag {lag:g} s: running {len(measurements)} readings")
        entry, positions[lag] = run_lag(rig, measurements, lag, ref, aligned)
        entries.append(entry)
    done = [e for e in entries if e["refused"] is None]
    if done:   # how far each lag's online positions are from the longest lag's (needs no truth)
        far = positions[max(e["lag_s"] for e in done)]
        for e in done:
            d = [np.linalg.norm(p - far[t]) for t, p in positions[e["lag_s"]].items() if t in far]
            e["online_difference_to_longest_m"] = {"rms": float(np.sqrt(np.mean(np.square(d)))) if d else None,
                                                   "max": float(max(d)) if d else None, "n": len(d)}
    out = {"source": source or {}, "truth": ref is not None, "lags": entries,
           "recommendation": recommend(entries, ref is not None),
           "order": "the lags in increasing order, one fixed-lag run each in this process, the machine anchor "
                    "(bench_raw.machine_anchor, per-update CPU p50) timed before and after each run",
           "notes": ("update_cpu_ms: main-thread CPU per periodic update (time.thread_time); "
                     f"update_cpu_ms_scaled: x {QUIET_ANCHOR_MS} / the mean of the anchors before and after the "
                     "run (a quiet machine's figure); real_time_factor: the log's span over the run's wall time; "
                     "states_in_window: at the end of the run; position_sigma_m_median: the median over the "
                     "updates of sqrt(trace) of the newest position's covariance; "
                     "online_difference_to_longest_m: the online positions against the longest lag's at the "
                     "same update times")}
    if ref is None:
        out["notes"] += ("; no truth given: no RMS, NEES or coverage, the rule uses the solution's own spread, "
                         "which says how sure the estimator is, not how right")
    if echo:
        echo(table(out))
    return out


def _fmt(v, spec: str) -> str:
    return format(v, spec) if v is not None else "-"


def table(rep: dict) -> str:
    """The sweep as a few lines of text (stderr)."""
    rows = [f"{'lag s':>6} {'RMS m':>7} {'NEES':>6} {'sigma m':>8} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} "
            f"{'scaled p50':>10} {'RTF':>6} {'states':>6} {'failed':>6}  health"]
    for e in rep["lags"]:
        if e["refused"] is not None:
            rows.append(f"{e['lag_s']:>6g} refused: {e['refused']}")
            continue
        c, f = e["update_cpu_ms"], _fmt
        rows.append(f"{e['lag_s']:>6g} {f(e.get('online_rms_m'), '7.3f')} {f(e.get('online_nees'), '6.2f')} "
                    f"{f(e['position_sigma_m_median'], '8.3f')} {c.get('p50', float('nan')):7.2f} "
                    f"{c.get('p99', float('nan')):7.2f} {c.get('max', float('nan')):7.2f} "
                    f"{e['update_cpu_ms_scaled'].get('p50', float('nan')):10.2f} {f(e['real_time_factor'], '6.1f')} "
                    f"{e['states_in_window']:>6} {e['failed_updates']:>6}  {e['health']}")
    rec = rep["recommendation"]
    if rec["lag_s"] is None:
        rows.append(f"no recommendation: {rec['reason']}")
    else:
        rows.append(f"suggested lag {rec['lag_s']:g} s: {rec['criterion']} {rec['value']:.3f} against "
                    f"{rec['longest_value']:.3f} at {rec['longest_lag_s']:g} s; its cost over the longest lag's: "
                    f"per-update p50 {_fmt(rec['cost_ratio'], '.2f')}x, p99 {_fmt(rec['cost_ratio_p99'], '.2f')}x, "
                    f"run {_fmt(rec['run_cpu_ratio'], '.2f')}x (rule: {rec['rule']})")
    return "\n".join(rows)
