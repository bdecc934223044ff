"""The paper's Scenario 2 (section V-B): plug-and-play navigation with 11
sensors that come and go (scenarios/scenario2.yaml keeps the schedule).

One live Estimator runs the whole stream; a LiveSelector watches the stream
(readings, staleness, health) and re-selects on the buffered last window at
every availability change, switching the active sensors without a restart.
Run once with at most 8 and once with at most 9 sensors; report the RMS of
each, every re-selection, and draw the activity timeline (paper Fig. 9).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from allsource.estimator import Estimator
from allsource.evaluation.metrics import Reference, error_stats
from allsource.selection.budget import Budget
from allsource.selection.config import SelectionConfig
from allsource.selection.policy import LiveSelector
from allsource.sim.scenario import Scenario, simulate
from .report import label
from .scenario1 import REPLAY_PARAMS
from .seeds import aggregate_scenario2, format_aggregate_scenario2, load_draw, run_over_seeds

SHORT = {"imu": "IMU", "pseudorange": "PR", "cam_a": "Cam.A", "mag": "Mag.", "compass": "Compass",
         "ranging": "Ranging", "baro": "Baro", "odom": "Odom", "cam_b": "Cam.B", "delta_range": "DR",
         "cam_c": "Cam.C"}


def build_scenario2(duration_s: float | None = None, seed: int | None = None) -> Scenario:
    sc = load_draw("scenario2", duration_s, seed)
    if duration_s is not None:
        end = float(duration_s)
        sc.schedule = {k: [(a, min(b, end)) for a, b in v if a < end] for k, v in sc.schedule.items()}
    return sc


def schedule_changes(sc: Scenario) -> list[tuple[float, str, str]]:
    """(t, 'online'|'offline', sensor) of the schedule, excluding the start and end of the run."""
    end = sc.route.duration_s
    out = []
    for sid, wins in sc.schedule.items():
        for a, b in wins:
            if a > 0:
                out.append((float(a), "online", sid))
            if b < end:
                out.append((float(b), "offline", sid))
    return sorted(out)


def run_live(res, max_sensors: int, cfg: SelectionConfig) -> dict:
    from allsource.progress import progress_bar, reporting
    est = Estimator(res.rig)
    live = LiveSelector(est, cfg.model_copy(update={"budget": Budget(max_sensors=max_sensors)}))
    w = time.perf_counter()
    with progress_bar(f"live run, at most {max_sensors} sensors", float(res.truth.t[-1])) as bar:
        sols = [s for s in live.run(reporting(res.measurements, bar)) if s is not None]
    wall = time.perf_counter() - w
    ref = Reference.from_truth(res.truth)
    st = error_stats([s.t for s in sols], [s.pose.translation() for s in sols], ref,
                     cov=[s.position_cov for s in sols])
    return {"max_sensors": max_sensors, "stats": st, "live": live, "est": est, "wall_s": wall,
            "t": np.array([s.t for s in sols]),
            "err": np.linalg.norm(np.array([s.pose.translation() for s in sols]) - ref.position([s.t for s in sols]), axis=1)}


def draw_timeline(sc: Scenario, runs: list[dict], path, short=SHORT) -> Path:
    from matplotlib.figure import Figure

    ids = [s.id for s in sc.sensors]
    end = sc.route.duration_s
    fig = Figure(figsize=(11, 2.9 * len(runs) + 2.2))
    axes = fig.subplots(len(runs) + 1, 1, sharex=True,
                             gridspec_kw={"height_ratios": [3] * len(runs) + [1.3]})
    for ax, r in zip(axes, runs):
        live = r["live"]
        for y, sid in enumerate(ids):
            for a, b in sc.schedule.get(sid, [(0.0, end)]):
                ax.barh(y, b - a, left=a, height=0.8, color="0.85", edgecolor="none")
            # before the initial selection every available sensor is used (light blue)
            rs = live.reselections
            t_first = rs[0].t if rs else end
            for a, b in sc.schedule.get(sid, [(0.0, end)]):
                if a < t_first:
                    ax.barh(y, min(b, t_first) - a, left=a, height=0.45, color="lightsteelblue")
            # selected spans: from each re-selection to the next
            for i, rsel in enumerate(rs):
                t1 = rs[i + 1].t if i + 1 < len(rs) else end
                if sid in rsel.chosen:
                    ax.barh(y, t1 - rsel.t, left=rsel.t, height=0.45, color="tab:blue")
        for rsel in live.reselections:
            ax.axvline(rsel.t, color="tab:red", lw=0.6, alpha=0.6)
        ax.set_yticks(range(len(ids)), [f"{i + 1}: {short.get(s, s)}" for i, s in enumerate(ids)], fontsize=8)
        ax.invert_yaxis()
        ax.set_title(f"at most {r['max_sensors']} sensors: RMS {r['stats'].rms_m:.2f} m "
                     f"(grey: available, blue: selected, light: before the first selection, red: re-selection)", fontsize=9)
    ax = axes[-1]
    for r in runs:
        ax.plot(r["t"], r["err"], lw=0.9, label=f"at most {r['max_sensors']}")
    ax.set_ylabel("3D error, m")
    ax.set_xlabel("time, s")
    ax.legend(fontsize=8)
    n_avail = [sum(any(a <= t < b for a, b in sc.schedule.get(s, [(0, end)])) for s in ids)
               for t in np.arange(0, end, 1.0)]
    axes[0].text(0.99, 1.02, f"available at once: max {max(n_avail)}", transform=axes[0].transAxes,
                 ha="right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


def run_scenario2(out: str | Path = "runs/scenario2", duration_s: float | None = None,
                  budgets=(8, 9), requirement_mps: float | None = 10.0 / 600.0, workers: int = 3,
                  seed: int | None = None, echo=print) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sc = build_scenario2(duration_s, seed)
    res = simulate(sc)
    echo(f"simulated {sc.name}: {res.truth.t[-1]:.0f} s, "
         f"{np.linalg.norm(np.diff(res.truth.p, axis=0), axis=1).sum() / 1000:.2f} km, "
         f"{len(res.measurements)} readings")
    changes = schedule_changes(sc)
    echo("availability changes: " + ", ".join(f"{t:g} s {k} {SHORT.get(s, s)}" for t, k, s in changes))
    cfg = SelectionConfig(drift_requirement_mps=requirement_mps, workers=workers, replay_params=REPLAY_PARAMS)
    runs, summary = [], []
    for k in budgets:
        r = run_live(res, k, cfg)
        runs.append(r)
        live = r["live"]
        echo(f"\n== at most {k} sensors: RMS {r['stats'].rms_m:.2f} m, median {r['stats'].median_m:.2f} m, "
             f"p90 {r['stats'].p90_m:.2f} m (live run {r['wall_s']:.0f} s wall)")
        echo(f"{'t s':>6}  {'trigger':<34} {'avail':>5}  {'wall s':>6}  chosen")
        for rs in live.reselections:
            trig = ", ".join(f"{e.kind} {SHORT.get(e.sensor_id, e.sensor_id or '')}".strip() for e in rs.trigger)
            echo(f"{rs.t:>6.1f}  {trig:<34} {len(rs.available):>5}  {rs.wall_s:>6.2f}  {label(rs.chosen, SHORT)}")
        # every schedule change must be followed by a re-selection triggered by it
        covered = []
        for t, kind, sid in changes:
            hit = next((rs for rs in live.reselections if rs.t >= t and
                        any(e.sensor_id == sid and e.kind == kind for e in rs.trigger)), None)
            covered.append({"t": t, "kind": kind, "sensor": sid,
                            "reselected_at": None if hit is None else hit.t})
        missing = [c for c in covered if c["reselected_at"] is None]
        echo(f"re-selections: {len(live.reselections)}; availability changes answered: "
             f"{len(covered) - len(missing)} of {len(covered)}"
             + (f" (missing: {missing})" if missing else "")
             + f"; median re-selection time {np.median([x.wall_s for x in live.reselections]):.2f} s")
        summary.append({"max_sensors": k, "rms_m": r["stats"].rms_m, "median_m": r["stats"].median_m,
                        "p90_m": r["stats"].p90_m, "coverage_3sigma": r["stats"].coverage_3sigma,
                        "live_wall_s": r["wall_s"], "changes": covered,
                        "reselections": [{"t": x.t, "trigger": [(e.kind, e.sensor_id) for e in x.trigger],
                                          "available": list(x.available), "chosen": list(x.chosen),
                                          "wall_s": x.wall_s} for x in live.reselections],
                        "rejections": {f"{a}|{b}": n for (a, b), n in r["est"].rejections.items()}})
    if len(runs) >= 2:
        a, b = summary[0], summary[1]
        echo(f"\nRMS with at most {a['max_sensors']}: {a['rms_m']:.2f} m; with at most "
             f"{b['max_sensors']}: {b['rms_m']:.2f} m")
        # which sensor the larger budget adds, over time
        extra = {}
        for ra, rb in zip(runs[0]["live"].reselections, runs[1]["live"].reselections):
            for s in set(rb.chosen) - set(ra.chosen):
                extra[s] = extra.get(s, 0) + 1
        echo("sensors the larger budget adds (re-selections): "
             + ", ".join(f"{SHORT.get(s, s)} x{n}" for s, n in sorted(extra.items(), key=lambda x: -x[1])))
    png = draw_timeline(sc, runs, out / "scenario2_timeline.png")
    result = {"scenario": sc.name, "duration_s": float(res.truth.t[-1]), "runs": summary,
              "schedule_changes": changes}
    (out / "scenario2.json").write_text(json.dumps(result, indent=1, default=float))
    echo(f"wrote {png}, {out / 'scenario2.json'}")
    return result


def run_scenario2_seeds(out: str | Path, seeds: list[int], duration_s: float | None = None,
                        budgets=(8, 9), workers: int = 3, echo=print) -> dict:
    """Scenario 2 once per seed (out/seed_<n>), then the RMS per limit over the seeds."""
    return run_over_seeds(
        out, seeds, lambda d, s: run_scenario2(d, duration_s, budgets, workers=workers, seed=s, echo=echo),
        aggregate_scenario2, format_aggregate_scenario2, "scenario2", echo)


def time_initial_selection(max_sensors: int = 8, duration_s: float = 30.0, oracle: bool = True,
                           workers: int = 3, echo=print) -> dict:
    """Wall time of the initial selection (first window, sensors online at the
    start) by the tree and by the exhaustive oracle, on Scenario 2."""
    from allsource.selection.baselines import oracle_window
    from allsource.selection.select import select_sensors
    sc = build_scenario2(duration_s)
    res = simulate(sc)
    avail = [s.id for s in sc.sensors if any(a <= 0.0 < b for a, b in sc.schedule.get(s.id, [(0, 1e9)]))]
    cfg = SelectionConfig(workers=workers, replay_params=REPLAY_PARAMS, budget=Budget(max_sensors=max_sensors))
    sel = select_sensors(res.rig, res.measurements, cfg, available=avail)
    out = {"tree_s": sel.timing["total_s"], "tree_n": sel.timing["n_evaluated"], "tree_chosen": sel.chosen}
    echo(f"Scenario 2 initial selection, {len(avail)} sensors online, at most {max_sensors}: "
         f"tree {out['tree_s']:.2f} s ({out['tree_n']} candidates) -> {label(sel.chosen, SHORT)}")
    if oracle:
        orc = oracle_window(res.rig, res.measurements, cfg, available=avail)
        out.update(oracle_s=orc.wall_s, oracle_n=len(orc.evals), oracle_chosen=orc.chosen)
        echo(f"  exhaustive oracle on the same window: {orc.wall_s:.2f} s ({len(orc.evals)} subsets) "
             f"-> {label(orc.chosen, SHORT)}")
    return out
