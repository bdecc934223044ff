"""`allsource bench --sweep lag`: online accuracy and per-update cost across
fixed-lag window lengths, for a scenario or a user's rig and log.

The lags are one batch (`allsource.batch`): a variant over the rig's
`estimator.lag_s`, one fixed-lag run per lag of the same input, cached under
its content key in the batch folder, which holds the batch's results table and
HTML summary. A lag the rig cannot use (shorter than its largest latency +
state_interval_s + one output period) is the batch's failed run, reported as
refused with the estimator's reason.

The recommendation is a rule applied to the numbers, stated in the JSON: the
shortest lag whose online RMS (with a truth) or position spread (without) is
within RMS_TOLERANCE of the longest lag's. Under the fixed lag the newest
state's estimate loses little by a shorter window (marginalization keeps what
the older states said), so the rule mostly trades cost against what a longer
window adds: room for late readings, relinearization of older states, camera
tracks; it is a suggestion to check, not a proof.
"""

from __future__ import annotations

import glob
import json
from pathlib import Path

import numpy as np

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


NO_LIMIT_S = 1e9   # the sweep stops no run: the batch's time limit, out of reach


def scenario_input(name: str, sensors=None, duration_s=None, seed=None) -> tuple[dict, dict]:
    """A scenario (a built-in name or a YAML file) as the batch's input, and the
    sweep's account of it."""
    from .bench import _scenario
    sc = _scenario(name, duration_s, seed)   # the scenario's own seed unless one is given
    inp = {"scenario": str(Path(name).resolve()) if name.endswith((".yaml", ".yml")) else name,
           "seeds": [sc.seed], "duration_s": sc.route.duration_s}
    if sensors:
        inp["sensors"] = list(sensors)
    return inp, {"scenario": sc.name, "seed": sc.seed, "duration_s": sc.route.duration_s,
                 "sensors": [s.id for s in sc.sensors if not sensors or s.id in sensors]}


def log_input(rig_path, log_path, truth_path=None) -> tuple[dict, dict]:
    """A user's rig and log, read in each run as `allsource run` reads them, and a
    truth in a format `allsource eval` reads (TUM, its truth.json saying the frame:
    in another frame the RMS follows an SE(3) alignment), or None. The rig and the
    truth are read here, so that their problems are told before any run (RigError,
    OSError, ValueError)."""
    from allsource.registry import default_registry
    from allsource.rig import load_rig
    from allsource.trajectory_io import read_tum
    rig = load_rig(rig_path, default_registry())
    if not Path(log_path).is_file():
        raise ValueError(f"{log_path}: no such log file")
    if truth_path is not None:
        read_tum(truth_path)
    inp = {"logs": glob.escape(str(Path(log_path).resolve())), "rig": str(Path(rig_path).resolve()),
           "truth": None if truth_path is None else str(Path(truth_path).resolve())}
    return inp, {"rig": str(rig_path), "log": str(log_path), "truth": None if truth_path is None else str(truth_path),
                 "sensors": [s.id for s in rig.sensors]}


def _entry(lag: float, row: dict, scale: float | None) -> dict:
    """A lag's figures from its batch row; `scale` (x QUIET_ANCHOR_MS / anchor) for a
    run timed in this process, None for one taken from the cache."""
    if row["status"] != "ok":
        return {"lag_s": lag, "refused": row["failure"], "run": row["run"]}
    cpu = {"p50": row["update_cpu_p50_ms"], "p99": row["update_cpu_p99_ms"], "max": row["update_cpu_max_ms"]}
    e = {"lag_s": lag, "refused": None, "run": row["run"], "timed_in_this_sweep": scale is not None,
         "update_cpu_ms": cpu, "update_cpu_ms_scaled": {k: v * scale for k, v in cpu.items()} if scale else {},
         "run_cpu_s": row["run_cpu_s"], "run_cpu_s_scaled": row["run_cpu_s"] * scale if scale else None,
         "run_wall_s": row["wall_s"], "real_time_factor": row["real_time_factor"], "updates": row["n_updates"],
         "states_in_window": row["states_in_window"], "failed_updates": row["failed_updates"],
         "health": row["health"], "position_sigma_m_median": row["position_sigma_median_m"]}
    if row.get("aligned_rms_m") is not None:
        e.update(online_rms_m=row["aligned_rms_m"], rms_after="se3 alignment (the truth is in another frame)")
    elif row.get("rms_m") is not None:
        e.update(online_rms_m=row["rms_m"], online_nees=row["nees_mean"],
                 coverage_3sigma=[row["coverage_e"], row["coverage_n"], row["coverage_u"]])
    return e


def _positions(run_dir: Path) -> dict:
    from allsource.trajectory_io import read_solutions_csv
    t, p, *_ = read_solutions_csv(run_dir / "solutions.csv")
    return {round(float(ti), 6): pi for ti, pi in zip(t, p)}


def run_sweep(inp: dict, lags, out, source: dict | None = None, echo=None) -> dict:
    """Every lag of `lags` on the input `inp` (a batch plan's input), as one batch
    in the folder `out`. Raises PlanError (a ValueError) when the input cannot be
    run."""
    from allsource.batch import code_version, expand, parse_plan, run_batch
    from allsource.batch.run import RUNS
    lags = sorted({float(x) for x in lags})
    plan = parse_plan({"name": "lag sweep", "inputs": [inp], "variants": {"overrides": {"estimator.lag_s": lags}},
                       "settings": {"smoother": "fixed_lag", "report": False, "time_limit_s": NO_LIMIT_S}})
    specs = expand(plan, Path.cwd(), code_version())
    if echo:
        echo(f"lags {', '.join(f'{x:g}' for x in lags)} s: {len(specs)} runs in {out}")
    # one run after another in this process (the serial executor), the lags in increasing
    # order, the anchor timed before and after: the cost ratios between lags are only
    # read within one process (across processes on a shared machine they mean little)
    anchor_before = machine_anchor()["update_cpu_p50_ms"]
    res = run_batch(specs, out, plan.name, workers=1, progress=echo is not None)
    anchor_after = machine_anchor()["update_cpu_p50_ms"]
    scale = QUIET_ANCHOR_MS / (0.5 * (anchor_before + anchor_after))
    ran = set(res.ran)
    entries = [_entry(json.loads(row["overrides"])["estimator.lag_s"], row, scale if row["run"] in ran else None)
               for row in res.rows]
    done = [e for e in entries if e["refused"] is None]
    if done:   # how far each lag's online positions are from the longest lag's (needs no truth)
        positions = {e["lag_s"]: _positions(Path(out) / RUNS / e["run"]) for e in done}
        far = positions[max(e["lag_s"] for e in done)]
        for e in done:
            d = [np.linalg.norm(p - far[t]) for t, p in positions[e["lag_s"]].items() if t in far]
            e["online_difference_to_longest_m"] = {"rms": float(np.sqrt(np.mean(np.square(d)))) if d else None,
                                                   "max": float(max(d)) if d else None, "n": len(d)}
    truth = inp.get("truth") is not None or "scenario" in inp
    out_rep = {"source": source or {}, "truth": truth, "lags": entries,
               "recommendation": recommend(entries, truth), "anchor_ms": [anchor_before, anchor_after],
               "batch": {"folder": str(out), "summary": str(res.paths["summary"]),
                         "table": str(res.paths["parquet"]), "ran": len(res.ran), "from_cache": len(res.reused)},
               "order": "one batch, its runs one after another in this process (the serial executor), the lags in "
                        "increasing order, the machine anchor (bench_raw.machine_anchor, per-update CPU p50) timed "
                        "before and after the batch",
               "notes": ("update_cpu_ms: main-thread CPU per periodic update (time.thread_time); "
                         f"update_cpu_ms_scaled: x {QUIET_ANCHOR_MS} / the mean of the anchors before and after the "
                         "batch (a quiet machine's figure), for the lags run in this sweep only: a lag taken from "
                         "the batch's cache was timed by another process, against which a ratio means little "
                         "(an empty batch folder times every lag again); run_cpu_s: the run's main-thread CPU; "
                         "real_time_factor: the log's span over the run's wall time; states_in_window: at the end "
                         "of the run; position_sigma_m_median: the median over the updates of sqrt(trace) of the "
                         "newest position's covariance; online_difference_to_longest_m: the online positions "
                         "against the longest lag's at the same update times; refused: the run's failure (the "
                         "estimator's reason for a lag too short)")}
    if not truth:
        out_rep["notes"] += ("; no truth given: no RMS, NEES or coverage, the rule uses the solution's own spread, "
                             "which says how sure the estimator is, not how right")
    if echo:
        echo(table(out_rep))
    return out_rep


def _fmt(v, spec: str) -> str:
    return format(v, spec) if v is not None else "-".rjust(int(spec.split(".")[0] or 0))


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
                    f"{f(e['position_sigma_m_median'], '8.3f')} {f(c['p50'], '7.2f')} {f(c['p99'], '7.2f')} "
                    f"{f(c['max'], '7.2f')} {f(e['update_cpu_ms_scaled'].get('p50'), '10.2f')} "
                    f"{f(e['real_time_factor'], '6.1f')} "
                    f"{e['states_in_window']:>6} {e['failed_updates']:>6}  {e['health']}")
    cached = [e["lag_s"] for e in rep["lags"] if e["refused"] is None and not e["timed_in_this_sweep"]]
    if cached:
        rows.append(f"lags {', '.join(f'{x:g}' for x in cached)} s from the batch's cache, timed by another process: "
                    f"no scaled figures (remove {rep['batch']['folder']} to time every lag again)")
    rec = rep["recommendation"]
    if rec["lag_s"] is None:
        rows.append(f"no recommendation: {rec['reason']}")
    else:
        rows.append(f"suggested lag {rec['lag_s']:g} s: {rec['criterion']} {rec['value']:.3f} against "
                    f"{rec['longest_value']:.3f} at {rec['longest_lag_s']:g} s; its cost over the longest lag's: "
                    f"per-update p50 {_fmt(rec['cost_ratio'], '.2f')}x, p99 {_fmt(rec['cost_ratio_p99'], '.2f')}x, "
                    f"run {_fmt(rec['run_cpu_ratio'], '.2f')}x (rule: {rec['rule']})")
    return "\n".join(rows)
