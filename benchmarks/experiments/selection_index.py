"""Which observability index predicts a subset's accuracy (Scenario 1, held-out seeds).

Per seed: every subset with the IMU replayed once on the selection's window
(`evaluate_subset`, with a probe that keeps what each candidate index needs),
and its full run over the route (`full_runs_batch`). Then, for every candidate
index: its Spearman rank correlation with the full-run RMS (over all subsets
and within each size), and the selection's checks with it - the tree (K = 3)
under the paper's ranking and under today's, greedy and the exhaustive search on
the window, each judged by the regret of its pick at every sensor-count budget
(pick's RMS over the best k-subset's) and, for the tree, by how many levels
the max-index node is the best of its level. Over the seeds: the median regret
over seeds x budgets, the levels won per seed and the mean Spearman.

A seed's window figures are kept in <out>/seed_<n>/window.json and its full
runs in the batch cache <out>/seed_<n>/full_runs, so a rerun (or one with more
seeds) only makes what is missing (the window figures are not keyed by the
code: remove a seed's window.json to replay it with other code).
`tables_from_cache` makes every index's tables from a finished study's
folder, read only, with no replay and no full run (an index added since is
judged on the same figures).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from allsource.selection.baselines import all_subsets, best_of_size, greedy_steps
from allsource.selection.budget import Budget
from allsource.selection.config import IndexScaling, SelectionConfig
from allsource.selection.evaluate import NodeEval, sigma_min_index, velocity_information, window_of
from allsource.selection.parallel import cpu_seconds, evaluate_many
from allsource.selection.ranking import score_sensors
from allsource.selection.select import choose, locate
from allsource.selection.tree import expand_tree, tree_nodes
from allsource.sim.scenario import simulate
from .report import label
from .scenario1 import REPLAY_PARAMS, SHORT, build_scenario1, full_run_of_row, full_runs_batch

REQUIREMENT_MPS = 0.075          # the scenario1 experiment's drift requirement
HORIZON_S = 100.0                # dead-reckoning horizon of the predicted position covariance
HEADING_WEIGHT = 0.1             # v^2 var(yaw) term of "velocity with heading", s^2
_PAPER = SelectionConfig(index="sigma_min")
_ROT1 = SelectionConfig(index="sigma_min", scaling=IndexScaling(rot_m_per_rad=1.0))


def probe(est, states) -> dict:
    """Everything the candidate indices read from one window replay."""
    last = states[-1]
    values = est.estimate_values()
    R = values.atPose3(last.pose).rotation().matrix()
    cov = np.linalg.inv(est.joint_marginal_information([last.pose, last.vel]))   # rot, pos (body), vel
    T = np.zeros((9, 9))
    T[0:3, 0:3] = T[3:6, 3:6] = R     # body -> navigation frame (the velocity is in it already)
    T[6:9, 6:9] = np.eye(3)
    cov = T @ cov @ T.T
    P, C, V = cov[3:6, 3:6], cov[3:6, 6:9], cov[6:9, 6:9]
    ahead = P + HORIZON_S * (C + C.T) + HORIZON_S ** 2 * V
    speed = float(np.mean([np.linalg.norm(values.atVector(s.vel)[:2]) for s in states]))
    # the positions' marginal information over the grid: every other variable marginalised
    pose_cov = np.linalg.inv(est.joint_marginal_information([s.pose for s in states]))
    pos = np.concatenate([np.arange(6 * i + 3, 6 * i + 6) for i in range(len(states))])
    pos_info = np.linalg.inv(pose_cov[np.ix_(pos, pos)])
    return {"sigma_min": sigma_min_index(est, states, _PAPER),
            "sigma_min_rot1": sigma_min_index(est, states, _ROT1),
            "sigma_min_position": float(max(np.linalg.eigvalsh(0.5 * (pos_info + pos_info.T))[0], 0.0)),
            "velocity": velocity_information(est, last),
            "pos_cov_max_eig": float(np.linalg.eigvalsh(P)[-1]),
            "pos_cov_ahead_trace_xy": float(np.trace(ahead[:2, :2])),
            "pos_cov_ahead_trace": float(np.trace(ahead)), "vel_trace": float(np.trace(V)),
            "vel_trace_xy": float(np.trace(V[:2, :2])), "yaw_var": float(cov[2, 2]), "speed_mps": speed,
            "cov9": cov.tolist()}   # rotation, position, velocity (navigation frame): for indices added later


def dead_reckoned_variance(w: dict) -> float:
    """Horizontal position variance (m^2) H = HORIZON_S after the window if the
    state went on unaided from the window's end: position, velocity and their
    cross-covariance give P + H(C + C^T) + H^2 V (the kept
    `pos_cov_ahead_trace_xy`); a heading error dpsi turns the track by dpsi, a
    lateral error of v H dpsi at H, so (v H)^2 var(yaw). No free weight: both
    terms are the variance at the same H (averaged over [0, H] the velocity and
    heading terms both take 1/3, so their ratio stays; only P and C would weigh
    more, and the window figures do not keep them apart)."""
    return w["pos_cov_ahead_trace_xy"] + (w["speed_mps"] * HORIZON_S) ** 2 * w["yaw_var"]


def dead_reckoned_variance_3d(w: dict) -> float:
    """dead_reckoned_variance with the vertical too: a subset that holds the
    horizontal and lets the height go (a planar lidar's) is judged by the 3-D
    error the full runs are ranked by. NaN for window figures kept before the
    probe kept the vertical."""
    return w.get("pos_cov_ahead_trace", math.nan) + (w["speed_mps"] * HORIZON_S) ** 2 * w["yaw_var"]


def _inv(x: float) -> float:
    return 1.0 / x if x > 0 and math.isfinite(x) else math.nan


# name -> (description, index from a subset's window figures; larger = better)
INDICES = {
    "sigma_min": ("sigma_min, pose + velocity in metres (the paper's; rotation x 100 m/rad)",
                  lambda w, route_s: w["sigma_min"]),
    "sigma_min_rot1": ("sigma_min, rotation x 1 m/rad (heading does not dominate)",
                       lambda w, route_s: w["sigma_min_rot1"]),
    "sigma_min_position": ("sigma_min of the position block", lambda w, route_s: w["sigma_min_position"]),
    "inv_drift": ("1 / predicted drift rate", lambda w, route_s: _inv(w["drift_mps"])),
    "inv_bound_route": ("1 / predicted 3-sigma bound at the route's end (drift fit)",
                        lambda w, route_s: _inv(w["bound0_m"] + w["drift_mps"] * route_s)),
    "inv_pos_cov_max_eig": ("1 / largest eigenvalue of the position covariance at the window's end",
                            lambda w, route_s: _inv(w["pos_cov_max_eig"])),
    "inv_pos_cov_ahead": (f"1 / trace of the predicted horizontal position covariance {HORIZON_S:g} s after "
                          "the window", lambda w, route_s: _inv(w["pos_cov_ahead_trace_xy"])),
    "velocity": ("1 / trace of the horizontal velocity covariance at the window's end (`velocity`)",
                 lambda w, route_s: w["velocity"]),
    "velocity_heading": (f"velocity with the heading: 1 / (tr V_xy + {HEADING_WEIGHT:g} v^2 var(yaw))",
                         lambda w, route_s: _inv(w["vel_trace_xy"]
                                                 + HEADING_WEIGHT * w["speed_mps"] ** 2 * w["yaw_var"])),
    "dead_reckoning": (f"1 / horizontal position variance dead-reckoned {HORIZON_S:g} s after the window, with "
                       "the heading: tr[P + H(C + C^T) + H^2 V]_xy + (v H)^2 var(yaw)",
                       lambda w, route_s: _inv(dead_reckoned_variance(w))),
    "velocity_3d": ("1 / trace of the 3-D velocity covariance at the window's end",
                    lambda w, route_s: _inv(w.get("vel_trace", math.nan))),
    "dead_reckoning_3d": (f"1 / 3-D position variance dead-reckoned {HORIZON_S:g} s after the window, with "
                          "the heading: tr[P + H(C + C^T) + H^2 V] + (v H)^2 var(yaw)",
                          lambda w, route_s: _inv(dead_reckoned_variance_3d(w))),
}
RANKINGS = {"paper": "the paper's heuristic (no absolute tier)", "today": "absolute first (today's)"}


def window_figures(res, cfg: SelectionConfig, subsets) -> list[dict]:
    """One replay of each subset on the window: drift fit and the probe's figures."""
    evals = evaluate_many(res.rig, res.measurements, subsets, cfg, probe=probe)
    return [{"sensors": list(e.sensors), "drift_mps": e.drift_mps, "bound0_m": e.bound0_m, "error": e.error,
             "wall_s": e.wall_s, **e.extra} for e in evals]


def rankings(res, cfg: SelectionConfig) -> dict[str, list[str]]:
    """The selection's ranking on the window, and the paper's (no sensor in
    the absolute tier: every one by dof x quality x signal)."""
    win = window_of(res.measurements, [s.id for s in res.rig.sensors], res.rig.initial.t, cfg.window_s)
    return {"today": [r.id for r in score_sensors(res.rig, win, cfg.window_s, pins=cfg.pins)],
            "paper": [r.id for r in score_sensors(res.rig, win, cfg.window_s, signal_min=math.inf,
                                                  pins=cfg.pins)]}


def _evals(window: list[dict], name: str, route_s: float) -> dict[frozenset, NodeEval]:
    fn = INDICES[name][1]
    out = {}
    for w in window:
        idx = math.nan if w["error"] else fn(w, route_s)
        out[frozenset(w["sensors"])] = NodeEval(tuple(w["sensors"]), drift_mps=w["drift_mps"], index=idx,
                                                error=w["error"])
    return out


def _pick_row(k: int, pick, runs) -> dict:
    best = best_of_size(runs, k)
    r = runs.get(frozenset(pick))
    rms = r.rms if r is not None else math.nan
    return {"k": k, "pick": list(pick), "rms_m": rms, "best": list(best.sensors) if best else None,
            "best_rms_m": best.rms if best else math.nan, "regret": rms / best.rms if best else math.nan}


def tree_checks(evals, runs, ranking, rig, cfg) -> dict:
    """The tree under `ranking` with these indices: the max-index node per level
    against the level's best, and the pick per budget against the best k-subset."""
    levels = expand_tree(ranking, cfg.max_nodes, cfg.branching)
    won = []
    for lv in levels:
        mark = choose([evals[n.key] for n in lv], None)[0]
        rms = [runs[n.key].rms for n in lv]
        won.append(bool(mark) and runs[frozenset(mark)].rms <= min(rms) + 1e-9)
    picks = []
    for k in range(1, len(ranking) + 1):
        c = cfg.model_copy(update={"budget": Budget(max_sensors=k)})
        within = locate(tree_nodes(levels), rig, c)
        picks.append(_pick_row(k, choose([evals[frozenset(s)] for s in within], cfg.drift_requirement_mps)[0],
                               runs))
    return {"levels_won": int(sum(won)), "n_levels": len(levels), "per_budget": picks,
            "median_regret": float(np.median([p["regret"] for p in picks]))}


def baseline_checks(evals, runs, order, rig, cfg) -> dict:
    """Greedy (index gain, as `greedy`) and the exhaustive search on the window
    (every subset within the budget, the selection's rule, as `oracle_window`)."""
    def judge(subsets):
        return [dataclasses.replace(evals[frozenset(s)], sensors=tuple(s)) for s in subsets]
    path = greedy_steps(order, judge, lambda s: True).steps
    n = len(order)
    greedy_picks = [_pick_row(k, path[k - 1].sensors, runs) for k in range(1, n + 1) if k <= len(path)]
    exhaustive = []
    for k in range(1, n + 1):
        pool = [evals[frozenset(s)] for s in all_subsets(order[0], order[1:], Budget(max_sensors=k), rig)]
        exhaustive.append(_pick_row(k, choose(pool, cfg.drift_requirement_mps)[0], runs))
    return {name: {"per_budget": p, "median_regret": float(np.median([r["regret"] for r in p]))}
            for name, p in (("greedy", greedy_picks), ("exhaustive", exhaustive))}


def _spearman(x, y) -> float:
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        return math.nan
    return float(spearmanr(x[ok], y[ok]).statistic)


def _horizontal_rms(run) -> float:
    return run.stats.horizontal_rms_m if run.stats is not None else math.nan


def study_seed(window: list[dict], runs, order, ranks: dict, rig, cfg, route_s: float) -> dict:
    """Every index's Spearman figures and checks on one seed's figures."""
    rms = {frozenset(w["sensors"]): runs[frozenset(w["sensors"])].rms for w in window}
    rms_h = {k: _horizontal_rms(runs[k]) for k in rms}
    sizes = sorted({len(w["sensors"]) for w in window})
    out = {}
    for name in INDICES:
        ev = _evals(window, name, route_s)
        keys = list(ev)
        within = {}
        for k in sizes:
            ks = [key for key in keys if len(key) == k]
            if len(ks) >= 3:
                within[k] = _spearman([ev[key].index for key in ks], [rms[key] for key in ks])
        out[name] = {"spearman": _spearman([ev[key].index for key in keys], [rms[key] for key in keys]),
                     "spearman_horizontal": _spearman([ev[key].index for key in keys], [rms_h[key] for key in keys]),
                     "spearman_by_size": within,
                     "tree": {r: tree_checks(ev, runs, ranks[r], rig, cfg) for r in RANKINGS},
                     **baseline_checks(ev, runs, order, rig, cfg)}
    return out


def selection_config(workers: int = 1) -> SelectionConfig:
    """The scenario1 experiment's: its requirement and its replay settings."""
    return SelectionConfig(drift_requirement_mps=REQUIREMENT_MPS, workers=workers, replay_params=REPLAY_PARAMS)


def run_seed(out: Path, sc, cfg: SelectionConfig, reuse: Path | None = None, echo=print,
             rigs: dict | None = None) -> dict:
    """The study on one draw `sc` (a Scenario): every subset with the motion source
    (`rigs`: if given, the draw's rig is kept in it under the seed)."""
    out.mkdir(parents=True, exist_ok=True)
    seed = sc.seed
    res = simulate(sc)
    if rigs is not None:
        rigs[seed] = res.rig
    ids = [s.id for s in res.rig.sensors]
    subsets = all_subsets(ids[0], ids[1:], Budget(), res.rig)
    cache = out / "window.json"
    timing = {}
    if cache.exists():
        window = json.loads(cache.read_text())
        echo(f"seed {seed}: window figures of {len(window)} subsets from {cache}")
    else:
        w, c = time.perf_counter(), cpu_seconds()
        window = window_figures(res, cfg, subsets)
        timing["window_wall_s"], timing["window_cpu_s"] = time.perf_counter() - w, cpu_seconds() - c
        cache.write_text(json.dumps(window, default=float))
        echo(f"seed {seed}: {len(window)} window replays, {timing['window_wall_s']:.0f} s wall, "
             f"{timing['window_cpu_s']:.0f} s CPU")
    w, c = time.perf_counter(), cpu_seconds()
    runs = full_runs_batch(sc, subsets, out / "full_runs", min(cfg.workers, 2), reuse=reuse)
    timing["full_runs_wall_s"], timing["full_runs_cpu_s"] = time.perf_counter() - w, cpu_seconds() - c
    echo(f"seed {seed}: full runs of {len(subsets)} subsets, {timing['full_runs_wall_s']:.0f} s wall, "
         f"{timing['full_runs_cpu_s']:.0f} s CPU (cached runs cost nothing)")
    result = seed_result(res, sc.seed, window, runs, cfg, timing)
    (out / "selection_index.json").write_text(json.dumps(result, indent=1, default=float))
    return result


def seed_result(res, seed: int, window: list[dict], runs, cfg: SelectionConfig, timing: dict) -> dict:
    """One seed's study from its window figures and full runs (`res`: the draw, for the rig and the ranking)."""
    route_s = float(res.truth.t[-1] - res.rig.initial.t)
    ranks = rankings(res, cfg)
    order = [r.id for r in score_sensors(res.rig, None, None, pins=cfg.pins)]
    return {"seed": seed, "route_s": route_s, "rankings": ranks, "timing": timing,
            "subsets": [{**w, "rms_m": runs[frozenset(w["sensors"])].rms,
                         "horizontal_rms_m": _horizontal_rms(runs[frozenset(w["sensors"])]),
                         "full_run_error": runs[frozenset(w["sensors"])].error} for w in window],
            "indices": study_seed(window, runs, order, ranks, res.rig, cfg, route_s)}


def cached_full_runs(folder: Path, subsets) -> dict:
    """The finished full runs in a full-runs folder (its runs/*/row.json), read
    only and whatever code made them: one row per subset, else an error."""
    rows = {}
    for f in sorted((Path(folder) / "runs").glob("*/row.json")):
        row = json.loads(f.read_text())
        key = frozenset(row["sensors"].split(","))
        if key in rows:
            raise ValueError(f"{folder}: two runs of {sorted(key)}; keep one full-runs folder per code")
        rows[key] = full_run_of_row(row)
    missing = [s for s in subsets if frozenset(s) not in rows]
    if missing:
        raise ValueError(f"{folder}: no full run of {len(missing)} subsets, e.g. {list(missing[0])}")
    return rows


def tables_from_cache(src: str | Path, seeds: list[int], out: str | Path, duration_s: float | None = 120.0,
                      echo=print) -> dict:
    """The study's tables for `seeds` from a finished study in `src` (its
    seed_<n>/window.json and seed_<n>/full_runs, read only; no replay, no full
    run): every index of INDICES, including ones added since, into `out`."""
    src = Path(src)
    if Path(out).resolve() == src.resolve():
        raise ValueError(f"{src} is read only here: give another output folder")
    cfg = selection_config()
    per_seed, rigs = {}, {}
    for s in seeds:
        sc = build_scenario1(duration_s, s)
        res = simulate(sc)
        rigs[s] = res.rig
        window = json.loads((src / f"seed_{s}" / "window.json").read_text())
        runs = cached_full_runs(src / f"seed_{s}" / "full_runs", [w["sensors"] for w in window])
        per_seed[s] = seed_result(res, s, window, runs, cfg, {})
    return write_study(out, seeds, duration_s, per_seed, echo, rigs)


def aggregate(per_seed: dict[int, dict]) -> dict:
    """Over the seeds, per index: mean Spearman, and per method the levels won
    per seed and the median regret over seeds x budgets."""
    out = {}
    for name in INDICES:
        r = [per_seed[s]["indices"][name] for s in per_seed]
        methods = {}
        for m in RANKINGS:
            t = [x["tree"][m] for x in r]
            methods[f"tree_{m}"] = {"levels_won": [x["levels_won"] for x in t],
                                    "median_regret": _median_regret(t)}
        for m in ("greedy", "exhaustive"):
            methods[m] = {"median_regret": _median_regret([x[m] for x in r])}
        out[name] = {"mean_spearman": float(np.nanmean([x["spearman"] for x in r])),
                     "mean_spearman_horizontal": float(np.nanmean([x["spearman_horizontal"] for x in r])), **methods}
    return out


class _Run:
    """A full run's RMS as `tree_checks` and `best_of_size` read it."""
    def __init__(self, sensors, rms):
        self.sensors, self.rms = tuple(sensors), rms
        self.stats = True if math.isfinite(rms) else None


def rank_one_fit(R: np.ndarray, sweeps: int = 500) -> np.ndarray:
    """c with R_ij ~ c_i c_j off the diagonal (least squares, by alternating
    updates). If each draw's ranking of the subsets is their expected ranking
    plus noise of its own, R_ij (the rank correlation of draws i and j) is
    c_i c_j, and c_i is draw i's rank correlation with the expected ranking."""
    n = len(R)
    c = np.full(n, math.sqrt(max(float(np.mean(R[~np.eye(n, dtype=bool)])), 1e-6)))
    for _ in range(sweeps):
        for i in range(n):
            j = np.arange(n) != i
            c[i] = float(np.dot(R[i, j], c[j]) / np.dot(c[j], c[j]))
    return c


def expectation_study(per_seed: dict[int, dict], rigs: dict, cfg: SelectionConfig) -> dict | None:
    """What the draw allows any index: with three seeds or more, the rank
    correlation of the seeds' full-run RMS between draws, each seed's
    correlation with the expected ranking (`rank_one_fit`), and, per seed, the
    checks of an index that knew each subset's expected accuracy: 1 / the
    geometric-mean RMS of the other seeds' full runs (leave one out; the window's
    drift rate for the requirement). No selection can compute it; it is the
    ceiling of a predictor of the expectation. And every index of each seed's
    window judged by that expected RMS instead of the seed's own (`on_expected`:
    Spearman, and the tree's levels and regret under today's ranking)."""
    seeds = list(per_seed)
    if len(seeds) < 3:
        return None
    rms = {s: {frozenset(x["sensors"]): x["rms_m"] for x in per_seed[s]["subsets"]} for s in seeds}
    keys = [k for k in rms[seeds[0]] if all(math.isfinite(rms[s].get(k, math.nan)) for s in seeds)]
    R = np.array([[_spearman([rms[a][k] for k in keys], [rms[b][k] for k in keys]) for b in seeds]
                  for a in seeds])
    ceiling = rank_one_fit(R)
    out = {"between_draws": R.tolist(), "expected_ranking_spearman": dict(zip(seeds, ceiling.tolist())),
           "per_seed": {}}
    for s in seeds:
        others = [o for o in seeds if o != s]
        # the expected accuracy: the other seeds' geometric-mean RMS
        expected = {k: _Run(sorted(k), math.exp(np.mean([math.log(rms[o][k]) for o in others]))) for k in keys}
        drift = {frozenset(x["sensors"]): x["drift_mps"] for x in per_seed[s]["subsets"]}
        ev = {k: NodeEval(tuple(sorted(k)), drift_mps=drift[k], index=1.0 / expected[k].rms) for k in keys}
        runs = {k: _Run(sorted(k), rms[s][k]) for k in keys}
        ranks = per_seed[s]["rankings"]
        # every index of this draw's window judged by the expected accuracy instead of this draw's
        window = [w for w in per_seed[s]["subsets"] if frozenset(w["sensors"]) in expected]
        on_expected = {}
        for name in INDICES:
            ei = _evals(window, name, per_seed[s]["route_s"])
            on_expected[name] = {
                "spearman": _spearman([ei[k].index for k in keys], [expected[k].rms for k in keys]),
                "tree": tree_checks(ei, expected, ranks["today"], rigs[s], cfg)}
        out["per_seed"][s] = {
            "spearman": _spearman([ev[k].index for k in keys], [rms[s][k] for k in keys]),
            "tree": {r: tree_checks(ev, runs, ranks[r], rigs[s], cfg) for r in RANKINGS},
            "on_expected": on_expected}
    out["adding_one"] = adding_one(rms, keys, seeds)
    return out


def adding_one(rms: dict, keys: list, seeds: list) -> dict:
    """Per sensor x, over the pairs S -> S + x of the subsets: in how many the
    RMS got more than 2 % worse on each seed, and on the seeds' geometric mean
    (the expected effect of adding x), with that mean ratio's median and max."""
    have = set(keys)
    sensors = sorted(set().union(*keys) - set.intersection(*map(set, keys)))
    out = {}
    for x in sensors:
        pairs = [k for k in keys if x not in k and (k | {x}) in have]
        ratio = {s: [rms[s][k | {x}] / rms[s][k] for k in pairs] for s in seeds}
        mean = np.exp(np.mean([np.log(ratio[s]) for s in seeds], axis=0))
        out[x] = {"pairs": len(pairs), "worse_per_seed": {s: int(np.sum(np.array(ratio[s]) > 1.02)) for s in seeds},
                  "worse_on_mean": int(np.sum(mean > 1.02)), "mean_ratio_median": float(np.median(mean)),
                  "mean_ratio_max": float(np.max(mean))}
    return out


def _median_regret(checks) -> float:
    return float(np.median([p["regret"] for c in checks for p in c["per_budget"]]))


def _f(x, fmt=".3f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def format_markdown(per_seed: dict[int, dict], agg: dict, expectation: dict | None = None) -> str:
    seeds = list(per_seed)
    head = "| " + " | ".join(f"seed {s}" for s in seeds)
    lines = ["### Spearman rank correlation of the index with the full-run RMS, all subsets", "",
             "| index " + head + " | mean |", "|---" * (len(seeds) + 2) + "|"]
    for name, (desc, _) in INDICES.items():
        lines.append(f"| {desc} | " + " | ".join(_f(per_seed[s]["indices"][name]["spearman"]) for s in seeds)
                     + f" | {_f(agg[name]['mean_spearman'])} |")
    lines += ["", "### Spearman with the full-run horizontal RMS, all subsets", "",
              "| index " + head + " | mean |", "|---" * (len(seeds) + 2) + "|"]
    for name, (desc, _) in INDICES.items():
        lines.append(f"| {desc} | " + " | ".join(_f(per_seed[s]["indices"][name]["spearman_horizontal"])
                                                  for s in seeds)
                     + f" | {_f(agg[name]['mean_spearman_horizontal'])} |")
    sizes = sorted({int(k) for s in seeds for k in per_seed[s]["indices"]["velocity"]["spearman_by_size"]})
    lines += ["", "### Within one size (Spearman over the k-subsets)", "",
              "| index | seed | " + " | ".join(f"k={k}" for k in sizes) + " |", "|---" * (len(sizes) + 2) + "|"]
    for name in INDICES:
        for s in seeds:
            by = {int(k): v for k, v in per_seed[s]["indices"][name]["spearman_by_size"].items()}
            lines.append(f"| {name} | {s} | " + " | ".join(_f(by.get(k), "+.2f") for k in sizes) + " |")
    n = max(len(x["sensors"]) for x in per_seed[seeds[0]]["subsets"])
    lines += ["", "### Tree checks (levels where the max-index node is the best of its level; median budget "
              f"regret, k = 1-{n})", "",
              "| index | method " + head + " | median regret, all seeds x budgets |",
              "|---" * (len(seeds) + 3) + "|"]
    for name in INDICES:
        for m, desc in RANKINGS.items():
            cells = [f"{t['levels_won']}/{t['n_levels']}, {_f(t['median_regret'])}"
                     for t in (per_seed[s]["indices"][name]["tree"][m] for s in seeds)]
            lines.append(f"| {name} | tree, {desc} | " + " | ".join(cells)
                         + f" | {_f(agg[name][f'tree_{m}']['median_regret'])} |")
        for m in ("greedy", "exhaustive"):
            cells = [_f(per_seed[s]["indices"][name][m]["median_regret"]) for s in seeds]
            lines.append(f"| {name} | {m} on the window | " + " | ".join(cells)
                         + f" | {_f(agg[name][m]['median_regret'])} |")
    if expectation:
        lines += ["", "### What the draw allows: the expected accuracy as the index", "",
                  "Rank correlation of the full-run RMS between two draws (seeds), over the subsets:", "",
                  "| seed " + head + " |", "|---" * (len(seeds) + 1) + "|"]
        for s, row in zip(seeds, expectation["between_draws"]):
            lines.append(f"| {s} | " + " | ".join(_f(v) for v in row) + " |")
        e = expectation["per_seed"]
        lines += ["", "| figure " + head + " |", "|---" * (len(seeds) + 1) + "|",
                  "| Spearman of the draw with the expected ranking (rank-one fit of the table above) | "
                  + " | ".join(_f(expectation["expected_ranking_spearman"][s]) for s in seeds) + " |",
                  "| Spearman of 1 / the other seeds' geometric-mean RMS with this seed's RMS | "
                  + " | ".join(_f(-e[s]["spearman"]) for s in seeds) + " |"]
        for m, desc in RANKINGS.items():
            lines.append(f"| its tree, {desc}: levels won, median regret | "
                         + " | ".join(f"{e[s]['tree'][m]['levels_won']}/{e[s]['tree'][m]['n_levels']}, "
                                      f"{_f(e[s]['tree'][m]['median_regret'])}" for s in seeds) + " |")
        lines += ["", "Every index of each seed's window judged by the expected accuracy instead of the seed's own "
                  "RMS (the other seeds' geometric-mean RMS): Spearman, then the tree's levels won (today's "
                  "ranking) and its median regret over the seeds x budgets:", "",
                  "| index " + head + " | mean | levels won | median regret |", "|---" * (len(seeds) + 4) + "|"]
        for name in INDICES:
            sp = [e[s]["on_expected"][name]["spearman"] for s in seeds]
            trees = [e[s]["on_expected"][name]["tree"] for s in seeds]
            lines.append(f"| {name} | " + " | ".join(_f(-x) for x in sp) + f" | {_f(-float(np.nanmean(sp)))} | "
                         + ", ".join(str(t["levels_won"]) for t in trees) + f" | {_f(_median_regret(trees))} |")
        lines += ["", "Adding one sensor (the pairs S -> S + x): pairs where the RMS got more than 2 % worse, "
                  "per seed and on the seeds' geometric mean RMS; that mean ratio's median and max:", "",
                  "| sensor " + head + " | on the mean | mean ratio: median, max |", "|---" * (len(seeds) + 3) + "|"]
        for x, a in expectation["adding_one"].items():
            lines.append(f"| {SHORT.get(x, x)} | " + " | ".join(f"{a['worse_per_seed'][s]}/{a['pairs']}" for s in seeds)
                         + f" | {a['worse_on_mean']}/{a['pairs']} | x{a['mean_ratio_median']:.2f}, "
                           f"x{a['mean_ratio_max']:.2f} |")
    default = SelectionConfig().index
    for s in seeds:
        r = per_seed[s]
        short = " > ".join(SHORT.get(i, i) for i in r["rankings"]["today"])
        lines += ["", f"#### Seed {s}: the selection's picks per budget ({default} index, ranking {short})", "",
                  "| k | pick | RMS m | best k-subset | RMS m | regret |", "|---|---|---|---|---|---|"]
        for p in r["indices"][default]["tree"]["today"]["per_budget"]:
            lines.append(f"| {p['k']} | {label(p['pick'], SHORT)} | {_f(p['rms_m'], '.2f')} | "
                         f"{label(p['best'] or (), SHORT)} | {_f(p['best_rms_m'], '.2f')} | {_f(p['regret'])} |")
    for s in seeds:
        r = per_seed[s]
        lines += ["", f"#### Seed {s}: every subset (with the IMU), by {r['route_s']:.0f} s RMS", "",
                  "| subset (+ IMU) | RMS m | sigma_min | velocity (m/s)^-2 | velocity_3d (m/s)^-2 | drift m/s |",
                  "|---|---|---|---|---|---|"]
        for x in sorted(r["subsets"], key=lambda x: (not math.isfinite(x["rms_m"]), x["rms_m"])):
            rest = [i for i in x["sensors"] if i != x["sensors"][0]]
            lines.append(f"| {label(rest, SHORT) if rest else label(x['sensors'][:1], SHORT)} | "
                         f"{_f(x['rms_m'], '.2f')} | "
                         f"{_f(x.get('sigma_min'), '.4g')} | {_f(x.get('velocity'), '.4g')} | "
                         f"{_f(_inv(x.get('vel_trace', math.nan)), '.4g')} | "
                         f"{_f(x['drift_mps'])} |")
    return "\n".join(lines)


def run_selection_index(out: str | Path, seeds: list[int], duration_s: float | None = 120.0, workers: int = 1,
                        reuse: Path | None = None, echo=print) -> dict:
    """The study over `seeds`: <out>/selection_index.json and .md."""
    if not seeds:
        raise ValueError("give at least one seed")
    if reuse is not None and len(seeds) != 1:
        raise ValueError("a full-runs cache to reuse belongs to one seed: give one seed with it")
    out = Path(out)
    cfg = selection_config(workers)
    rigs = {}
    per_seed = {s: run_seed(out / f"seed_{s}", build_scenario1(duration_s, s), cfg, reuse, echo, rigs)
                for s in seeds}
    return write_study(out, seeds, duration_s, per_seed, echo, rigs)


def write_study(out: str | Path, seeds: list[int], duration_s: float | None, per_seed: dict, echo=print,
                rigs: dict | None = None) -> dict:
    """The seeds' aggregate and tables: <out>/selection_index.json and .md
    (`rigs`, seed -> the draw's rig: the expectation study's trees, three seeds or more)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    agg = aggregate(per_seed)
    expectation = expectation_study(per_seed, rigs, selection_config()) if rigs else None
    text = format_markdown(per_seed, agg, expectation)
    (out / "selection_index.json").write_text(json.dumps(
        {"seeds": seeds, "duration_s": duration_s, "requirement_mps": REQUIREMENT_MPS,
         "indices": {k: v[0] for k, v in INDICES.items()}, "aggregate": agg, "expectation": expectation,
         "per_seed": {str(s): r for s, r in per_seed.items()}}, indent=1, default=float))
    (out / "selection_index.md").write_text(text + "\n")
    echo(text)
    echo(f"wrote {out / 'selection_index.json'}, {out / 'selection_index.md'}")
    return {"aggregate": agg, "per_seed": per_seed, "expectation": expectation}
