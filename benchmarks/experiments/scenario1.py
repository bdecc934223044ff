"""The paper's Scenario 1 (section V-A): initial selection among 7 sensors.

Builds the scenario (scenarios/scenario1.yaml), runs the selection on the
first window with every tree node evaluated (the whole Fig. 6), replays the
full run of every node (and, for the regret table, of every subset the
exhaustive oracle considers), and writes the tree table, the regret table, a
PNG of the tree and a JSON of every figure.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from allsource.evaluation.metrics import ErrorStats
from allsource.selection.baselines import all_subsets, greedy, oracle_window
from allsource.selection.budget import Budget
from allsource.selection.config import SelectionConfig
from allsource.selection.replay import FullRun
from allsource.selection.select import choose, select_sensors
from allsource.sim.scenario import Scenario, simulate
from .report import draw_tree, format_regret, format_tree, label, tree_rows
from .seeds import aggregate, format_aggregate, load_draw, run_over_seeds

SHORT = {"imu": "IMU", "cam_front": "Cam.F", "cam_left": "Cam.L", "cam_right": "Cam.R",
         "lidar2d": "Lidar2D", "compass": "Compass", "mag": "Mag."}


# the candidates' 20 s graphs use at most 40 stage-1 / 15 mature features per camera
# frame (the live estimator keeps the rig's 100 / 30): about half the build time,
# indices within ~5-10 % of the uncapped ones on this scenario
REPLAY_PARAMS = {"camera": {"selection": {"enabled": True, "max_stage1": 40, "min_mature": 15}}}


def build_scenario1(duration_s: float | None = None, seed: int | None = None) -> Scenario:
    return load_draw("scenario1", duration_s, seed)


def run_scenario1(out: str | Path = "runs/scenario1", duration_s: float | None = None,
                  requirement_mps: float = 0.075, workers: int = 3, oracle: str = "full",
                  seed: int | None = None, echo=print) -> dict:
    """oracle: 'full' (window and full run of every subset), 'window' (window
    only, regret against the tree nodes), 'none'."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sc = build_scenario1(duration_s, seed)
    w = time.perf_counter()
    res = simulate(sc)
    echo(f"simulated {sc.name}: {res.truth.t[-1] - res.truth.t[0]:.0f} s, "
         f"{np.linalg.norm(np.diff(res.truth.p, axis=0), axis=1).sum() / 1000:.2f} km, "
         f"{len(res.measurements)} readings ({time.perf_counter() - w:.1f} s)")
    cfg = SelectionConfig(drift_requirement_mps=requirement_mps, workers=workers,
                          replay_params=REPLAY_PARAMS)
    ids = [s.id for s in res.rig.sensors]

    # 1. the whole tree on the first window (Fig. 6), timed
    sel = select_sensors(res.rig, res.measurements, cfg, evaluate_all=True)
    tree_time = sel.timing["total_s"]
    echo(sel.summary())
    echo(f"whole tree ({sel.timing['n_evaluated']} nodes) on the first {cfg.window_s:g} s: "
         f"{tree_time:.2f} s wall with {workers} workers")

    # 2. the selection per budget k (located nodes only, as the system would run it), timed
    per_k = []
    for k in range(1, len(ids) + 1):
        s = select_sensors(res.rig, res.measurements, cfg, budget=Budget(max_sensors=k))
        per_k.append({"k": k, "chosen": list(s.chosen), "reason": s.reason,
                      "candidates": [list(c) for c in s.candidates],
                      "meeting": [list(c) for c in s.meeting], "wall_s": s.timing["total_s"]})
        echo(f"  k={k}: {label(s.chosen, SHORT)} from {len(s.candidates)} candidates "
             f"({s.timing['total_s']:.2f} s) - {s.reason}")

    # 3. baselines on the window
    orc_w = oracle_window(res.rig, res.measurements, cfg) if oracle != "none" else None
    gr = greedy(res.rig, res.measurements, cfg)

    # 4. full runs: every tree node, and every oracle subset
    tree_sets = [n.sensors for lv in sel.levels for n in lv]
    subsets = list(tree_sets)
    if oracle == "full":
        subsets += [s for s in all_subsets(ids[0], ids[1:], Budget(), res.rig)
                    if frozenset(s) not in {frozenset(t) for t in tree_sets}]
    w = time.perf_counter()
    runs = full_runs_batch(sc, subsets, out / "full_runs", min(workers, 2))
    full_time = time.perf_counter() - w
    echo(f"full runs of {len(subsets)} subsets: {full_time:.0f} s wall")

    rows = tree_rows(sel, runs)
    table = format_tree(rows, SHORT)
    echo(table)

    # 5. regret per budget k: chosen node's full-run RMS over the best k-subset's
    regret = []
    for pk in per_k:
        k = pk["k"]
        pool = [r for key, r in runs.items() if len(key) == k and r.stats is not None]
        if not pool or frozenset(pk["chosen"]) not in runs:
            continue
        best = min(pool, key=lambda r: r.rms)
        ch = runs[frozenset(pk["chosen"])]
        regret.append({"k": k, "chosen": pk["chosen"], "chosen_rms": ch.rms, "best": list(best.sensors),
                       "best_rms": best.rms, "regret": ch.rms / best.rms, "n_pool": len(pool)})
    echo("regret (full-run RMS of the chosen node / best k-subset"
         + (" of all subsets, exhaustive)" if oracle == "full" else " among the tree nodes)"))
    echo(format_regret(regret, SHORT))

    # 6. checks the issue asks for
    levels = sorted({r["level"] for r in rows})
    best_idx_rms = [next(r["rms_m"] for r in rows if r["level"] == lv and r["max_index"]) for lv in levels]
    level_min_rms = [min(r["rms_m"] for r in rows if r["level"] == lv) for lv in levels]
    wins = sum(1 for lv, b, m in zip(levels, best_idx_rms, level_min_rms) if b <= m + 1e-9)
    med_regret = float(np.median([r["regret"] for r in regret])) if regret else math.nan
    falls = all(b >= a - 1e-9 for a, b in zip(level_min_rms[1:], level_min_rms[:-1]))
    checks = {
        "rms_of_max_index_node_per_level": best_idx_rms,
        "lowest_rms_per_level": level_min_rms,
        "lowest_rms_falls_with_level": falls,
        "max_index_node_is_best_of_level": f"{wins} of {len(levels)}",
        "median_regret": med_regret,
        "tree_selection_wall_s": tree_time,
        "selection_wall_s_per_budget": {pk["k"]: pk["wall_s"] for pk in per_k},
        "oracle_window_wall_s": orc_w.wall_s if orc_w else None,
        "oracle_window_n": len(orc_w.evals) if orc_w else None,
        "greedy_wall_s": gr.wall_s, "greedy_n_evaluated": gr.n_evaluated,
    }
    echo(f"max-index node has the lowest full-run RMS of its level in {wins} of {len(levels)} levels; "
         f"median regret {med_regret:.3f}; lowest RMS per level falls with the level: {falls}")
    echo(f"selection time: whole tree {tree_time:.2f} s; per budget "
         + ", ".join(f"k={pk['k']} {pk['wall_s']:.2f} s" for pk in per_k)
         + (f"; exhaustive oracle on the window ({len(orc_w.evals)} subsets) {orc_w.wall_s:.2f} s" if orc_w else "")
         + f"; greedy ({gr.n_evaluated} evaluations) {gr.wall_s:.2f} s")
    if orc_w is not None:
        ch, why, _ = choose(orc_w.evals, cfg.drift_requirement_mps)
        echo(f"oracle on the window, no budget: {label(ch, SHORT)}")
    echo(f"greedy order: " + " -> ".join(label(e.sensors, SHORT) for e in gr.steps))

    png = draw_tree(rows, out / "scenario1_tree.png", SHORT,
                    f"Scenario 1: ternary tree, index and drift from the first {cfg.window_s:g} s, "
                    f"error over {res.truth.t[-1]:.0f} s")
    result = {"scenario": sc.name, "duration_s": float(res.truth.t[-1]), "index_note": sel.index_note,
              "ranking": [r.describe() for r in sel.ranking], "tree": rows, "per_budget": per_k,
              "regret": regret, "checks": checks, "full_runs_wall_s": full_time,
              "greedy": [list(e.sensors) for e in gr.steps],
              "oracle_window": [{"sensors": list(e.sensors), "index": e.index, "drift_mps": e.drift_mps}
                                for e in (orc_w.evals if orc_w else [])],
              "all_full_runs": [{"sensors": list(r.sensors), "rms_m": r.rms, "error": r.error}
                                for r in runs.values()]}
    (out / "scenario1.json").write_text(json.dumps(result, indent=1, default=float))
    (out / "scenario1_tree.txt").write_text(table + "\n\n" + format_regret(regret, SHORT) + "\n")
    echo(f"wrote {png}, {out / 'scenario1.json'}, {out / 'scenario1_tree.txt'}")
    return result


def full_runs_batch(sc: Scenario, subsets, out: Path, workers: int,
                    reuse: Path | None = None) -> dict[frozenset, FullRun]:
    """The full-history run of every subset (as selection.replay.full_run judges one),
    as one `allsource batch` in `out`: cached under each run's content key, so a stopped
    experiment resumes, and a rerun of the same scenario only redoes the selection.
    `reuse`: another such folder, read only: its finished runs of the same draw and
    code are copied in (whatever order it listed a subset's sensors in)."""
    import yaml
    from allsource.batch import code_version, expand, parse_plan, run_batch
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.yaml").write_text(yaml.safe_dump(sc.model_dump(mode="json"), sort_keys=False))
    plan = parse_plan({"name": f"{sc.name} seed {sc.seed}: full runs", "inputs": [
        {"scenario": "scenario.yaml", "seeds": [sc.seed]}], "variants": {"sensors": [list(s) for s in subsets]},
        "settings": {"smoother": "full", "report": False}})
    specs = expand(plan, out, code_version())
    if reuse is not None:
        copy_finished_runs(specs, Path(reuse), out, code_version())
    res = run_batch(specs, out, plan.name, workers=workers)
    return {frozenset(r["sensors"].split(",")): full_run_of_row(r) for r in res.rows}


def full_run_of_row(r: dict) -> FullRun:
    """A batch row (a run's row.json) as the selection's FullRun."""
    error = r["failure"] or (f"{r['failed_updates']} failed iSAM2 updates" if r["failed_updates"] else None)
    st = None if error else ErrorStats(r["n_judged"], r["rms_m"], r["median_m"], r["p90_m"], r["max_m"],
                                       horizontal_rms_m=r["horizontal_rms_m"], vertical_rms_m=r["vertical_rms_m"])
    return FullRun(tuple(r["sensors"].split(",")), st, r["run_wall_s"], error)


def copy_finished_runs(specs, src: Path, out: Path, code: str) -> int:
    """Copy into out/runs the runs of `specs` that `src` (another full-runs
    folder, not written to) finished: a run there counts only if its content key
    is the one this draw, these settings and this code give its subset."""
    import shutil
    from allsource.batch.plan import Variant, content_key
    from allsource.batch.run import RUNS, cached_row
    found = {}
    s0 = specs[0]   # the draw and settings every run of the plan shares
    for row_file in sorted((src / RUNS).glob("*/row.json")):
        row = json.loads(row_file.read_text())
        if row.get("status") != "ok" or not row.get("sensors"):
            continue
        sensors = tuple(row["sensors"].split(","))
        if content_key(s0.input, Variant(sensors=sensors), s0.settings, code) == row_file.parent.name:
            found[frozenset(sensors)] = row_file.parent
    n = 0
    for s in specs:
        folder = found.get(frozenset(s.variant.sensors))
        if folder is None or cached_row(s, out / RUNS) is not None:
            continue
        tmp = out / RUNS / f".tmp-{s.key}"
        shutil.copytree(folder, tmp, dirs_exist_ok=True)
        row = json.loads((tmp / "row.json").read_text())
        row.update(run=s.key, sensors=",".join(s.variant.sensors), variant=s.variant.label)
        (tmp / "row.json").write_text(json.dumps(row, allow_nan=True))
        tmp.rename(out / RUNS / s.key)
        n += 1
    return n


def run_scenario1_seeds(out: str | Path, seeds: list[int], duration_s: float | None = None,
                        requirement_mps: float = 0.075, workers: int = 3, echo=print) -> dict:
    """Scenario 1 once per seed (each in out/seed_<n>, with its own full-run
    cache), then the checks on the RMS means over the seeds (seeds.py)."""
    return run_over_seeds(
        out, seeds, lambda d, s: run_scenario1(d, duration_s, requirement_mps, workers, "full", s, echo),
        aggregate, lambda agg: format_aggregate(agg, SHORT), "scenario1", echo)


def parallel_speedup(duration_s: float = 25.0, workers: int = 3, echo=print) -> dict:
    """Wall time of the whole Scenario-1 tree on the first window, serial
    versus a local process pool (and Ray when installed)."""
    sc = build_scenario1(duration_s)
    res = simulate(sc)
    cfg = SelectionConfig(workers=workers, replay_params=REPLAY_PARAMS)
    out = {}
    for ex in ("serial", "process", "ray"):
        if ex == "ray":
            try:
                import ray  # noqa: F401
            except ImportError:
                echo("ray: not installed (pip install 'allsource[ray]'), skipped")
                continue
        c = cfg.model_copy(update={"executor": ex})
        s = select_sensors(res.rig, res.measurements, c, evaluate_all=True)
        out[ex] = s.timing["evaluate_s"]
        echo(f"{ex:>8}: {s.timing['n_evaluated']} nodes in {out[ex]:.2f} s wall")
    if "process" in out:
        echo(f"speed-up of the process pool ({workers} workers): {out['serial'] / out['process']:.2f}x")
    return out


def wall_on_cores(cpu_s, workers: int, cores: float = 2.0) -> float:
    """Wall time of jobs of `cpu_s` CPU seconds each on `workers` processes that
    share `cores` free cores evenly, handed out longest first (as evaluate_many
    does): the wall time of a selection on an otherwise idle machine, from CPU
    times measured on a shared one."""
    todo = sorted(cpu_s, reverse=True)
    running: list[float] = []
    t = 0.0
    while todo or running:
        while todo and len(running) < workers:
            running.append(todo.pop(0))
        rate = min(1.0, cores / len(running))   # of a core, per running process
        first = min(running)
        t += first / rate
        running = [r - first for r in running]
        running.remove(0.0)
    return t


def time_selection(duration_s: float | None = None, workers: int = 3, oracle: bool = True,
                   requirement_mps: float = 0.075, echo=print) -> dict:
    """Wall and CPU time of Scenario 1's selection on the first window: the
    whole tree, each sensor-count budget (located candidates only), and the
    exhaustive oracle. CPU counts the candidates' worker processes too: on a
    shared machine it is the figure that does not depend on the neighbours.
    Per budget also the longest candidate's CPU and the wall time on 2 free
    cores that the candidates' CPU times give (wall_on_cores, plus the ranking
    and the process pool's start-up, the CPU not spent in a candidate)."""
    sc = build_scenario1(duration_s)
    res = simulate(sc)
    cfg = SelectionConfig(drift_requirement_mps=requirement_mps, workers=workers, replay_params=REPLAY_PARAMS)
    out = {}
    s = select_sensors(res.rig, res.measurements, cfg, evaluate_all=True)
    out["tree_all_s"], out["tree_all_cpu_s"] = s.timing["total_s"], s.timing["cpu_s"]
    echo(f"whole tree, {s.timing['n_evaluated']} nodes: {out['tree_all_s']:.2f} s wall, "
         f"{out['tree_all_cpu_s']:.2f} s CPU")
    for k in range(1, len(res.rig.sensors) + 1):
        s = select_sensors(res.rig, res.measurements, cfg, budget=Budget(max_sensors=k))
        cpus = [s.evals[frozenset(c)].cpu_s for c in s.candidates]
        rest = max(s.timing["cpu_s"] - sum(cpus), 0.0)
        idle = wall_on_cores(cpus, workers) + rest
        out[f"k{k}_s"], out[f"k{k}_cpu_s"] = s.timing["total_s"], s.timing["cpu_s"]
        out[f"k{k}_longest_cpu_s"], out[f"k{k}_idle_2core_s"] = max(cpus, default=0.0), idle
        echo(f"  at most {k}: {len(s.candidates)} candidates, {s.timing['total_s']:.2f} s wall, "
             f"{s.timing['cpu_s']:.2f} s CPU (longest candidate {max(cpus, default=0.0):.2f}, "
             f"outside the candidates {rest:.2f}; on 2 free cores ~{idle:.2f} s wall) "
             f"-> {label(s.chosen, SHORT)}")
    if oracle:
        o = oracle_window(res.rig, res.measurements, cfg)
        out["oracle_s"], out["oracle_cpu_s"] = o.wall_s, o.cpu_s
        echo(f"exhaustive oracle on the window, {len(o.evals)} subsets: {o.wall_s:.2f} s wall, "
             f"{o.cpu_s:.2f} s CPU")
    return out
