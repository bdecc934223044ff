"""Experiments judged over several seeds; Scenario 1's aggregation.

One seed is one draw of the route and of every sensor's noise. The selection
decides at 20 s; whether its choice was right over 420 s is then partly that
draw (one compass minute averaging -0.7 deg decides between two subsets). The
figure a user can rely on is the expected error, so here every subset's
full-run RMS is averaged over the seeds (the arithmetic mean: the expected RMS)
and the checks of the single run are made on those means:

- the policy at level L (or budget k) is what the selection picked in each
  seed; its figure is the mean over seeds of the RMS of each seed's pick;
- the level's best is the lowest mean RMS of the nodes at that level in any
  seed's tree; the oracle's best k-subset is the lowest mean RMS of all
  k-subsets: one fixed subset, as no selection can know the draw.

Input: the result dicts of `run_scenario1` (one per seed, oracle "full").
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable

import numpy as np

from .report import label


def load_draw(name: str, duration_s: float | None = None, seed: int | None = None):
    """A scenario with its route length and seed (one draw) set where given."""
    from allsource.sim.scenario import load_scenario
    sc = load_scenario(name)
    if duration_s is not None:
        sc.route.duration_s = float(duration_s)
    if seed is not None:
        sc.seed = int(seed)
    return sc


def parse_seeds(text: str) -> list[int]:
    """'21,22,23' -> [21, 22, 23]; ValueError unless they are distinct integers."""
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"seeds must be integers separated by commas, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct integers, got {text!r}")
    return seeds


def run_over_seeds(out: str | Path, seeds: list[int], run_one: Callable[[Path, int], dict],
                   aggregate_fn: Callable[[dict], dict], format_fn: Callable[[dict], str], name: str,
                   echo=print) -> dict:
    """run_one(out/seed_<n>, n) for each seed, then aggregate_fn on the results;
    writes <out>/<name>_seeds.json and .txt."""
    if not seeds:
        raise ValueError("give at least one seed")
    out = Path(out)
    results = {}
    for s in seeds:
        echo(f"=== seed {s}")
        results[s] = run_one(out / f"seed_{s}", s)
    agg = aggregate_fn(results)
    text = format_fn(agg)
    echo(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}_seeds.json").write_text(json.dumps(agg, indent=1, default=float))
    (out / f"{name}_seeds.txt").write_text(text + "\n")
    echo(f"wrote {out / (name + '_seeds.json')}, {out / (name + '_seeds.txt')}")
    return agg


def _rms_by_subset(result: dict) -> dict[frozenset, float]:
    return {frozenset(r["sensors"]): r["rms_m"] for r in result["all_full_runs"]
            if r.get("error") is None and r["rms_m"] is not None and math.isfinite(r["rms_m"])}


def aggregate(results: dict[int, dict]) -> dict:
    """results: {seed: run_scenario1 result}. Returns per-level, per-budget
    figures and the checks, on RMS means over the seeds."""
    if not results:
        raise ValueError("no seeds to aggregate")
    seeds = sorted(results)
    per_seed = {s: _rms_by_subset(results[s]) for s in seeds}
    common = set.intersection(*(set(d) for d in per_seed.values()))
    if not common:
        raise ValueError("the seeds share no subset with a full run")
    mean = {k: float(np.mean([per_seed[s][k] for s in seeds])) for k in common}

    def policy(picks: dict[int, frozenset]) -> float:
        if any(p not in per_seed[s] for s, p in picks.items()):
            return math.nan
        return float(np.mean([per_seed[s][p] for s, p in picks.items()]))

    levels = sorted({r["level"] for s in seeds for r in results[s]["tree"]})
    level_rows = []
    for lv in levels:
        picks = {s: frozenset(next(r["sensors"] for r in results[s]["tree"]
                                   if r["level"] == lv and r["max_index"])) for s in seeds}
        nodes = {frozenset(r["sensors"]) for s in seeds for r in results[s]["tree"] if r["level"] == lv}
        nodes &= common
        if not nodes:   # no node of this level ran in every seed: nothing to judge it on
            continue
        best = min(nodes, key=mean.__getitem__)
        p = policy(picks)
        level_rows.append({"level": lv, "picks": {s: sorted(picks[s]) for s in seeds}, "policy_rms_m": p,
                           "best": sorted(best), "best_rms_m": mean[best],
                           "win": bool(p <= mean[best] * (1 + 1e-9))})

    budget_rows = []
    ks = sorted({pk["k"] for s in seeds for pk in results[s]["per_budget"]})
    for k in ks:
        picks = {s: frozenset(next(pk["chosen"] for pk in results[s]["per_budget"] if pk["k"] == k))
                 for s in seeds}
        pool = [key for key in common if len(key) == k]
        if not pool:
            continue
        best = min(pool, key=mean.__getitem__)
        p = policy(picks)
        budget_rows.append({"k": k, "picks": {s: sorted(picks[s]) for s in seeds}, "policy_rms_m": p,
                            "best": sorted(best), "best_rms_m": mean[best], "regret": p / mean[best],
                            "n_pool": len(pool)})

    lowest = [r["best_rms_m"] for r in level_rows]
    wins = sum(r["win"] for r in level_rows)
    regrets = [r["regret"] for r in budget_rows]
    checks = {
        "seeds": seeds,
        "max_index_node_is_best_of_level": f"{wins} of {len(level_rows)}",
        "wins": wins, "n_levels": len(level_rows),
        "median_regret": float(np.median(regrets)) if regrets else math.nan,
        "lowest_rms_per_level": lowest,
        "lowest_rms_falls_with_level": all(b <= a + 1e-9 for a, b in zip(lowest, lowest[1:])),
        "policy_rms_per_level": [r["policy_rms_m"] for r in level_rows],
        "per_seed": {s: {k: results[s]["checks"][k] for k in
                         ("max_index_node_is_best_of_level", "median_regret", "lowest_rms_falls_with_level")}
                     for s in seeds},
    }
    return {"levels": level_rows, "budgets": budget_rows, "checks": checks,
            "mean_rms": [{"sensors": sorted(k), "rms_m": v} for k, v in sorted(mean.items(), key=lambda x: x[1])]}


def _sorted(sensors, short) -> list[str]:
    """Display order: that of the `short` names (the rig's order), then by id."""
    order = list(short or {})
    return sorted(sensors, key=lambda s: (order.index(s) if s in order else len(order), s))


def _picks(picks: dict, short) -> str:
    labels = {s: label(_sorted(v, short), short) for s, v in picks.items()}
    if len(set(labels.values())) == 1:
        return next(iter(labels.values())) + " (every seed)"
    return "; ".join(f"{s}: {v}" for s, v in labels.items())


def format_aggregate(agg: dict, short: dict | None = None) -> str:
    c = agg["checks"]
    lines = [f"over seeds {', '.join(map(str, c['seeds']))}: full-run RMS averaged over the seeds (m)",
             "", "per tree level: the max-index node of each seed vs the level's best node",
             f"{'lvl':>3}  {'policy RMS':>10}  {'best RMS':>8}  win  best node / picks"]
    for r in agg["levels"]:
        lines.append(f"{r['level']:>3}  {r['policy_rms_m']:>10.2f}  {r['best_rms_m']:>8.2f}  "
                     f"{'yes' if r['win'] else ' no'}  best {label(_sorted(r['best'], short), short)}; "
                     f"picked {_picks(r['picks'], short)}")
    lines += ["", "per budget k: regret = mean RMS of the selection's picks / lowest mean RMS of any k-subset",
              f"{'k':>3}  {'policy RMS':>10}  {'best RMS':>8}  {'regret':>6}  best k-subset"]
    for r in agg["budgets"]:
        lines.append(f"{r['k']:>3}  {r['policy_rms_m']:>10.2f}  {r['best_rms_m']:>8.2f}  {r['regret']:>6.3f}  "
                     f"{label(_sorted(r['best'], short), short)}; picked {_picks(r['picks'], short)}")
    lines += ["", f"max-index node best of its level (on the means) in {c['max_index_node_is_best_of_level']} "
                  f"levels; median regret {c['median_regret']:.3f}; lowest mean RMS falls with the level: "
                  f"{c['lowest_rms_falls_with_level']}",
              "per seed: " + "; ".join(f"{s}: {v['max_index_node_is_best_of_level']}, median regret "
                                        f"{v['median_regret']:.3f}, falls {v['lowest_rms_falls_with_level']}"
                                        for s, v in c["per_seed"].items())]
    return "\n".join(lines)


def aggregate_scenario2(results: dict[int, dict]) -> dict:
    """Scenario 2 over seeds: per sensor limit, the live run's RMS in each seed
    and its mean; whether every availability change got its re-selection in
    every seed."""
    if not results:
        raise ValueError("no seeds to aggregate")
    seeds = sorted(results)
    limits = [r["max_sensors"] for r in results[seeds[0]]["runs"]]
    rows = []
    for i, k in enumerate(limits):
        per = {s: results[s]["runs"][i]["rms_m"] for s in seeds}
        rows.append({"max_sensors": k, "rms_m": per, "mean_rms_m": float(np.mean(list(per.values())))})
    answered = all(c["reselected_at"] is not None for s in seeds for run in results[s]["runs"]
                   for c in run["changes"])
    checks = {"seeds": seeds, "every_change_answered": answered}
    if len(rows) >= 2:
        a, b = rows[0], rows[1]
        checks["mean_rms_falls_with_the_limit"] = b["mean_rms_m"] < a["mean_rms_m"]
        checks["seeds_where_it_falls"] = sum(b["rms_m"][s] < a["rms_m"][s] for s in seeds)
    return {"limits": rows, "checks": checks}


def format_aggregate_scenario2(agg: dict) -> str:
    c = agg["checks"]
    seeds = c["seeds"]
    lines = [f"{'limit':>5}  {'mean RMS m':>10}  " + "  ".join(f"{'seed ' + str(s):>9}" for s in seeds)]
    for r in agg["limits"]:
        lines.append(f"{r['max_sensors']:>5}  {r['mean_rms_m']:>10.3f}  "
                     + "  ".join(f"{r['rms_m'][s]:>9.3f}" for s in seeds))
    lines.append(f"every availability change answered by a re-selection in every seed: {c['every_change_answered']}")
    if "mean_rms_falls_with_the_limit" in c:
        lo, hi = agg["limits"][0]["max_sensors"], agg["limits"][1]["max_sensors"]
        lines.append(f"mean RMS with at most {hi} below that with at most {lo}: "
                     f"{c['mean_rms_falls_with_the_limit']} (in {c['seeds_where_it_falls']} of {len(seeds)} seeds)")
    return "\n".join(lines)
