"""`allsource bench`: measured, not guessed.

Per update: main-thread CPU (`time.thread_time`) and wall time, p50 / p90 /
p99 / max; real-time factor; resident memory over the run; Python
CustomFactor callbacks per update; the replay ratio (the whole run against a
bare backend of the same kind fed the recorded updates, with the per-update
readout); in-order against delayed delivery. Times are compared as ratios
within one run because the machine is shared and noisy.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import gtsam
import numpy as np

from allsource.core.backend import isam2_params, make_backend
from allsource.core.state_graph import relinearize_threshold_vectors, relinearize_thresholds
from allsource.estimator import Estimator
from allsource.progress import progress_bar
from allsource.runner import log_out_of_collector
from allsource.sim.delivery import with_latency
from allsource.sim.scenario import load_scenario, simulate

_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE / 2**20


def _stats_ms(x) -> dict:
    x = 1e3 * np.asarray(x, float)
    if not x.size:
        return {}
    return {"p50": float(np.percentile(x, 50)), "p90": float(np.percentile(x, 90)),
            "p99": float(np.percentile(x, 99)), "max": float(x.max()), "mean": float(x.mean())}


def _scenario(name: str, duration_s: float | None, seed: int | None):
    sc = load_scenario(name)
    upd = {}
    if duration_s is not None:
        upd["route"] = sc.route.model_copy(update={"duration_s": float(duration_s)})
    if seed is not None:
        upd["seed"] = int(seed)
    return sc.model_copy(update=upd) if upd else sc


def _with_smoother(rig, smoother: str):
    return rig.model_copy(update={"estimator": rig.estimator.model_copy(update={"smoother": smoother})})


def timed_run(rig, measurements, smoother: str, record: bool = False, rss_every_s: float = 60.0,
              progress=None, anchor_every_s: float | None = None) -> dict:
    """Run the stream through one estimator; per-update figures and memory over time.
    `anchor_every_s`: also time the machine anchor between readings every so many
    seconds of the stream (its time is left out of the run's), so that a long run's
    windows can be compared on a machine whose speed drifts."""
    from .bench_raw import machine_anchor
    est = Estimator(_with_smoother(rig, smoother), record=record)
    rss, next_rss = [], -np.inf
    anchors, next_anchor, aside_wall, aside_cpu = [], -np.inf if anchor_every_s else np.inf, 0.0, 0.0
    with log_out_of_collector():   # as `allsource run` does: the collector's passes scan no log
        w0, c0 = time.perf_counter(), time.thread_time()
        for i, m in enumerate(measurements):
            est.process(m)
            if m.t_arrival >= next_rss:
                rss.append((float(m.t_arrival), rss_mb()))
                next_rss = m.t_arrival + rss_every_s
            if m.t_arrival >= next_anchor:
                aw, ac = time.perf_counter(), time.thread_time()
                anchors.append((float(m.t_arrival), machine_anchor(300)["update_cpu_p50_ms"]))
                aside_wall += time.perf_counter() - aw
                aside_cpu += time.thread_time() - ac
                next_anchor = m.t_arrival + anchor_every_s
            if progress is not None and i % 5000 == 0:
                progress(m.t_arrival)
        est.finish()
    rss.append((float(est.clock), rss_mb()))
    wall, cpu = time.perf_counter() - w0 - aside_wall, time.thread_time() - c0 - aside_cpu
    if anchor_every_s:
        anchors.append((float(est.clock), machine_anchor(300)["update_cpu_p50_ms"]))
    sols = est.solutions
    return {"estimator": est, "wall_s": wall, "cpu_s": cpu, "rss": rss, "anchors": anchors,
            "t": np.array([s.t_update for s in sols]), "cpu": np.array([s.cpu_s for s in sols]),
            "upd_wall": np.array([s.wall_s for s in sols]), "callbacks": np.array([s.callbacks for s in sols]),
            "after": np.array([s.after_cpu_s for s in sols])}


def replay(est: Estimator):
    """The recorded updates fed to a bare backend of the same kind, with the same
    per-update readout (latest pose and its marginal): the backend, and the
    main-thread CPU it took."""
    b = make_backend(est.smoother, isam2_params(est.cfg, relinearize_thresholds(est.cfg, est.motion.variables),
                                                est.smoother != "full"),
                     relinearize_threshold_vectors(est.cfg, est.motion.variables),
                     est.solver.recorded_kinds.get,   # its refreshes anchor as the run's did
                     est.cfg.fixed_lag_order)
    c0 = time.thread_time()
    newest = None
    for r in est.records:
        if r.refresh:
            # the run's later removals name the slots of its refreshed window: the replay
            # refreshes where the run did, or its slots would name other factors
            if b.refresh() is None:
                raise RuntimeError("the replay did not refresh its window where the run did")
            continue
        b.update(r.graph, r.values, r.stamps, r.removed, r.cutoff, r.last)
        for k in r.values.keys():
            if gtsam.Symbol(k).chr() == ord("x"):
                newest = k if newest is None or gtsam.Symbol(k).index() > gtsam.Symbol(newest).index() else newest
        if newest is not None and r.graph.size():
            try:
                b.value(newest, "calculateEstimatePose3")
                b.marginal_covariance(newest)
            except (RuntimeError, IndexError):   # marginalized since
                newest = None
    return b, time.thread_time() - c0


def parse_sensor_sets(text: str) -> list[list[str]]:
    """'imu,gps;imu,gps,baro' -> [['imu', 'gps'], ['imu', 'gps', 'baro']]; ValueError on an empty set."""
    sets = [[x.strip() for x in part.split(",") if x.strip()] for part in text.split(";")]
    if len(sets) < 2 or not all(sets):
        raise ValueError(f"sensor sets are ';'-separated lists of comma-separated ids, two at least (got {text!r})")
    return sets


def run_sensor_sets(scenario: str, sets: list[list[str]], duration_s: float | None = None,
                    seed: int | None = None, repeats: int = 2, echo=None) -> dict:
    """Fixed-lag runs of each sensor set of a scenario, alternated `repeats` times in
    this process: the per-update CPU of each set pooled over its runs, and its p50 over
    the first set's (the machine's drift falls on every set alike)."""
    from allsource.evaluation.metrics import Reference, error_stats
    from .bench_raw import machine_anchor
    sc = _scenario(scenario, duration_s, seed)
    sims = [simulate(sc, s) for s in sets]
    anchor_before = machine_anchor()
    cpu: list[list[np.ndarray]] = [[] for _ in sets]
    rows = [{} for _ in sets]
    for rep in range(repeats):
        for i, sim in enumerate(sims):
            r = timed_run(sim.rig, sim.measurements, "fixed_lag")
            est = r.pop("estimator")
            cpu[i].append(r["cpu"])
            if rep == 0:
                sols = est.solutions
                st = error_stats([s.t for s in sols], [s.pose.translation() for s in sols],
                                 Reference.from_truth(sim.truth), None, [s.position_cov for s in sols])
                rows[i] = {"sensors": [s.id for s in sim.rig.sensors], "states": est.n_states,
                           "states_in_window": len(est.timeline), "online_rms_m": st.rms_m,
                           "rejections": sum(est.rejections.values())}
            rows[i].setdefault("run_cpu_s", []).append(r["cpu_s"])
            if echo:
                echo(f"run {rep + 1}/{repeats}, {','.join(sets[i])}: p50 {1e3 * np.median(r['cpu']):.2f} ms")
            del est
    for row, c in zip(rows, cpu):
        row["update_cpu_ms"] = _stats_ms(np.concatenate(c))
        row["update_cpu_p50_ms_per_run"] = [float(1e3 * np.median(x)) for x in c]
    base = rows[0]["update_cpu_ms"]["p50"]
    for row in rows:
        row["p50_over_first"] = row["update_cpu_ms"]["p50"] / base
    return {"scenario": sc.name, "seed": sc.seed, "duration_s": sims[0].truth.duration, "repeats": repeats,
            "sets": rows, "machine": {"anchor_before": anchor_before, "anchor_after": machine_anchor()},
            "notes": "update_cpu_ms: main-thread CPU per periodic update of the fixed-lag runs, pooled over the "
                     "repeats; the sets' runs alternate in one process; machine.anchor_*: bench_raw."
                     "machine_anchor's per-update CPU before and after"}


# the demo's, which bench_raw.py builds by hand: IMU + GPS and any of the others
RAW_SENSORS = {"imu", "gps", "baro", "compass", "odom"}


def overhead(rig, measurements, ref, repeats: int = 2) -> dict:
    """Whole-run and per-update CPU of the estimator over the hand-written GTSAM
    loop on the same readings, alternated in this process (medians of `repeats`)."""
    from .bench_raw import raw_demo_run
    from allsource.evaluation.metrics import error_stats
    est_cpu, raw_cpu, est_p50, raw_p50 = [], [], [], []
    for _ in range(repeats):
        e = timed_run(rig, measurements, "fixed_lag")
        est_cpu.append(e["cpu_s"])
        est_p50.append(float(np.median(e["cpu"])))
        with log_out_of_collector():   # on the same terms as the estimator's run
            r = raw_demo_run(rig, measurements)
        raw_cpu.append(r["cpu_s"])
        raw_p50.append(float(np.median(r["cpu"])))
    sols = e["estimator"].solutions
    st_e = error_stats([s.t for s in sols], [s.pose.translation() for s in sols], ref)
    st_r = error_stats([s[0] for s in r["solutions"]], [s[1].translation() for s in r["solutions"]], ref)
    return {"span_s": float(measurements[-1].t_arrival), "estimator_cpu_s": float(np.median(est_cpu)),
            "raw_cpu_s": float(np.median(raw_cpu)), "whole_run_ratio": float(np.median(est_cpu) / np.median(raw_cpu)),
            "update_p50_ratio": float(np.median(est_p50) / np.median(raw_p50)),
            "estimator_rms_m": st_e.rms_m, "raw_rms_m": st_r.rms_m}


def _window_p50(t, cpu, lo, hi) -> float | None:
    sel = (t >= lo) & (t < hi)
    return 1e3 * float(np.median(cpu[sel])) if sel.sum() >= 10 else None


def history_check(sim, main_run: dict, start_s: float, window_s: float = 300.0) -> dict:
    """Does an update cost more after a long history? The last windows of the
    stream, timed in the run over the whole stream and in one that starts late
    (at start_s, from the truth), alternated (the main run, late, whole, late):
    the ratio of their p50s over the same 5-minute windows of the route. Unlike
    a ratio of early to late windows, the route is the same on both sides."""
    import gtsam
    R, p, v = sim.truth.at(start_s)
    ypr = gtsam.Rot3(R).ypr()
    ini = sim.rig.initial.model_copy(update={"t": float(start_s), "position": tuple(map(float, p)),
                                             "velocity": tuple(map(float, v)),
                                             "rpy_deg": tuple(np.degrees([ypr[2], ypr[1], ypr[0]]))})
    late_rig = sim.rig.model_copy(update={"initial": ini})
    late_ms = [m for m in sim.measurements if m.t_valid > start_s + 1e-9]
    end = float(main_run["t"].max())
    lows = np.arange(start_s + window_s, end - window_s + 1.0, window_s)   # the late run's first window settles

    def windows(r):
        return np.array([_window_p50(r["t"], r["cpu"], lo, lo + window_s) for lo in lows])
    whole = [windows(main_run)]
    late = [windows(timed_run(late_rig, late_ms, "fixed_lag"))]
    whole.append(windows(timed_run(sim.rig, sim.measurements, "fixed_lag")))
    late.append(windows(timed_run(late_rig, late_ms, "fixed_lag")))
    whole, late = np.mean(whole, axis=0), np.mean(late, axis=0)
    return {"late_start_s": float(start_s), "windows_s": [[float(lo), float(lo + window_s)] for lo in lows],
            "whole_p50_ms": whole.tolist(), "late_p50_ms": late.tolist(),
            "whole_over_late": float(whole.mean() / late.mean())}


def _max_diff(a, b) -> float:
    ta = {round(t, 6): p.translation() for t, p, _ in a}
    d = [np.linalg.norm(ta[round(t, 6)] - p.translation()) for t, p, _ in b if round(t, 6) in ta]
    return float(max(d)) if d else float("nan")


def run_bench(scenario: str = "demo", sensors: list[str] | None = None, latency_s: float = 2.0,
              seed: int | None = None, duration_s: float | None = None, smoothers=("fixed_lag", "full"),
              delayed: bool = True, echo=None) -> dict:
    sc = _scenario(scenario, duration_s, seed)
    sim = simulate(sc, sensors)
    duration = sim.truth.duration
    from allsource.evaluation.metrics import Reference, error_stats
    ref = Reference.from_truth(sim.truth)
    from .bench_raw import machine_anchor
    anchor_before = machine_anchor()   # how fast the machine is now: read absolute figures against it
    if echo:
        echo(f"machine anchor (raw GTSAM IMU + GPS, fixed lag): p50 {anchor_before['update_cpu_p50_ms']:.2f} ms")
    out = {"scenario": sc.name, "seed": sc.seed, "sensors": [s.id for s in sim.rig.sensors],
           "duration_s": duration, "distance_km": sim.truth.distance() / 1000,
           "measurements": len(sim.measurements), "runs": {}}
    for sm in smoothers:
        if echo:
            echo(f"{sm}: running {duration:.0f} s of {sc.name}")
        # timed without recording: the records keep every factor of the run alive, and the
        # garbage collector's passes over them land in the updates (Scenario 1: p50 +20 %). The
        # replay ratio comes from a second, recorded run of the first 600 s at most
        with progress_bar(f"{sm} ({sc.name}, {duration:.0f} s)", duration, enabled=echo is not None) as bar:
            r = timed_run(sim.rig, sim.measurements, sm, record=False, progress=bar,
                          anchor_every_s=300.0 if duration >= 1800 else None)
        est = r.pop("estimator")
        t, cpu = r["t"], r["cpu"]
        sols = est.solutions
        st = error_stats([s.t for s in sols], [s.pose.translation() for s in sols], ref,
                         None, [s.position_cov for s in sols])
        rss = np.array(r["rss"])
        span = min(duration, 600.0)
        rp = timed_run(sim.rig, [m for m in sim.measurements if m.t_arrival <= span], sm, record=True)
        # a rebuilt backend (a failed update) is not in the records: such a run has no replay
        replay_cpu = None if rp["estimator"].failed_updates else replay(rp["estimator"])[1]
        run_cpu = rp["cpu_s"]
        del rp
        run = {
            "update_cpu_ms": _stats_ms(cpu), "update_wall_ms": _stats_ms(r["upd_wall"]),
            "after_update_cpu_ms": _stats_ms(r["after"]), "update_and_after_cpu_ms": _stats_ms(cpu + r["after"]),
            "run_wall_s": r["wall_s"], "run_cpu_s": r["cpu_s"], "real_time_factor": duration / r["wall_s"],
            "updates": len(cpu), "states": est.n_states, "states_in_window": len(est.timeline),
            "callbacks_per_update": {"mean": float(r["callbacks"].mean()) if len(cpu) else 0.0,
                                     "max": int(r["callbacks"].max()) if len(cpu) else 0},
            "rss_mb": [[float(a), float(b)] for a, b in rss],
            "online_rms_m": st.rms_m, "online_nees": st.nees_mean, "coverage_3sigma": list(st.coverage_3sigma),
            "replay_cpu_s": replay_cpu, "replay_ratio": run_cpu / replay_cpu if replay_cpu else None,
            "replay_span_s": span,
            "failed_updates": len(est.failed_updates), "rejections": sum(est.rejections.values()),
        }
        if duration >= 1800:
            first, last = _window_p50(t, cpu, 300, 900), _window_p50(t, cpu, duration - 600, duration + 1)
            run["p50_min5_15_ms"], run["p50_last10min_ms"] = first, last
            run["p50_last10min_over_min5_15"] = last / first
            # the same ratio with each window's p50 over the machine anchor timed beside it
            # (between readings, every 5 minutes of the stream): the machine's drift taken out
            an = np.array(r["anchors"])
            a_first = float(np.median(an[(an[:, 0] >= 300) & (an[:, 0] <= 900), 1]))
            a_last = float(np.median(an[an[:, 0] >= duration - 600, 1]))
            run["anchor_p50_ms"] = [[float(x), float(y)] for x, y in an]
            run["p50_last10min_over_min5_15_anchored"] = (last / a_last) / (first / a_first)
            # the whole run in 10-minute windows from minute 5, and the line through them: a
            # growth shows as a slope, a slow minute of the machine as one window off the line
            lows = np.arange(300.0, duration - 599.0, 600.0)
            p50s = np.array([_window_p50(t, cpu, lo, lo + 600) for lo in lows])
            slope, icpt = np.polyfit(lows + 300, p50s, 1)
            run["p50_per_10min_ms"] = [[float(lo), float(p)] for lo, p in zip(lows, p50s)]
            run["p50_trend_ms_per_hour"] = float(slope * 3600)
            run["p50_trend_end_over_start"] = float((icpt + slope * (lows[-1] + 300)) / (icpt + slope * (lows[0] + 300)))
            if sm == "fixed_lag":
                if echo:
                    echo(f"{sm}: the last 20 minutes again from a late start (history check)")
                run["history_check"] = history_check(sim, r, duration - 1200.0)
            sel = rss[:, 0] >= 1800
            if sel.any():
                run["rss_growth_min30_to_end_mb"] = float(rss[-1, 1] - rss[sel][0, 1])
        out["runs"][sm] = run
        if echo:
            both = run["update_and_after_cpu_ms"]
            echo(f"  {sm}: p50/p99 {run['update_cpu_ms']['p50']:.1f}/{run['update_cpu_ms']['p99']:.1f} ms "
                 f"(with the work after the solution {both['p50']:.1f}/{both['p99']:.1f}), "
                 f"RTF {run['real_time_factor']:.1f}, RMS {st.rms_m:.3f} m")
        del est
    if "fixed_lag" in smoothers and {"imu", "gps"} <= set(out["sensors"]) <= RAW_SENSORS:
        if echo:
            echo("overhead against the hand-written GTSAM loop (bench_raw.py)")
        out["overhead"] = overhead(sim.rig, [m for m in sim.measurements if m.t_arrival <= 600.0], ref)
    if delayed:
        sm = smoothers[0]
        rig_in, ms_in = with_latency(sim.rig, sim.measurements, latency_s, 1, delayed=False)
        rig_d, ms_d = with_latency(sim.rig, sim.measurements, latency_s, 1, delayed=True)
        r_in = timed_run(rig_in, ms_in, sm)
        r_d = timed_run(rig_d, ms_d, sm)
        out["delayed"] = {
            "smoother": sm, "max_latency_s": latency_s, "in_order_cpu_s": r_in["cpu_s"],
            "delayed_cpu_s": r_d["cpu_s"], "delayed_over_in_order": r_d["cpu_s"] / r_in["cpu_s"],
            "max_trajectory_difference_m": _max_diff(r_in["estimator"].trajectory(batch=True),
                                                     r_d["estimator"].trajectory(batch=True)),
        }
    out["machine"] = {"python": platform.python_version(), "processor": platform.processor() or platform.machine(),
                      "cpus": os.cpu_count(), "anchor_before": anchor_before, "anchor_after": machine_anchor()}
    out["notes"] = ("update_cpu_ms: main-thread CPU per periodic update (time.thread_time), up to its solution; "
                    "after_update_cpu_ms: the work run once the solution is out, before the next update (the "
                    "refresh of a stale window); update_and_after_cpu_ms: the two summed per update; "
                    "replay_ratio: whole-run CPU / CPU of a bare backend of the same kind fed the recorded "
                    "updates with the per-update readout (preintegration and factor building are ours); "
                    "rss_mb: [arrival time s, resident MB] through the run (includes the simulation); "
                    "overhead: the estimator's CPU over bench_raw.py's hand-written GTSAM loop building the "
                    "same graph with the same backend and readout (the demo's IMU + GPS and any of its other "
                    "sensors), alternated in-process; "
                    "machine.anchor_*: bench_raw.machine_anchor's per-update CPU before and after the runs (the "
                    "machine's speed then: issue 16 measured 0.50 ms); history_check (runs of 30 min or more): "
                    "the last 20 minutes' p50 in the whole run over that of a run started 20 minutes before the "
                    "end, the same windows of the route, alternated")
    return out


def run_outage(seeds: int = 10, t_out: float = 150.0, length_s: float = 120.0, echo=None,
               out: str | Path = "runs/outage", workers: int | None = None) -> dict:
    """Consistency over an aiding loss: the demo's IMU + GPS, the GPS out for
    length_s from t_out, seeds 1..seeds, as one batch (its runs cached in
    `out`). Per seed and pooled: mean NEES and 3-sigma coverage per axis over
    the outage and 5 s after it."""
    from allsource.batch import code_version, expand, parse_plan, run_batch
    plan = parse_plan({"name": "GPS outage", "inputs": [
        {"scenario": "demo", "seeds": list(range(1, seeds + 1)), "sensors": ["imu", "gps"]}],
        "settings": {"outages": [{"sensor": "gps", "from_s": t_out, "to_s": t_out + length_s}],
                     "window_s": [t_out, t_out + length_s + 5], "report": False}})
    res = run_batch(expand(plan, Path.cwd(), code_version()), out, plan.name, workers=workers,
                    progress=echo is not None)
    if res.failed:
        raise RuntimeError(f"outage runs failed: {[(r['input'], r['failure']) for r in res.failed]}")
    rows = []
    for r in res.rows:
        cover = [r["coverage_e"], r["coverage_n"], r["coverage_u"]]
        rows.append({"seed": r["seed"], "nees": r["nees_mean"], "coverage_3sigma": cover,
                     "max_error_m": r["max_axis_error_m"], "max_error_over_sigma": r["max_error_over_sigma"]})
        if echo:
            echo(f"outage seed {r['seed']}: NEES {r['nees_mean']:.2f}, cover {np.round(cover, 2)}")
    n = np.array([r["n_judged"] for r in res.rows])
    inside = np.rint(np.array([x["coverage_3sigma"] for x in rows]) * n[:, None])   # updates within 3 sigma
    pooled = inside.sum(axis=0) / n.sum()
    return {"seeds": rows, "mean_nees": float(np.mean([r["nees"] for r in rows])),
            "pooled_coverage_3sigma": pooled.tolist(), "outage": [t_out, t_out + length_s],
            "batch": str(res.paths["summary"])}
