"""`allsource bench --gnss-outliers SEEDS`: the innovation gate alone (no
robust loss) against GNSS outliers, over seeds of the demo. Per seed, the demo's
five sensors twice, as one batch: clean, and with 5 % of the GPS fixes moved
50-500 m (the simulator's outlier option). A seed passes when its online RMS
with the outliers is within `limit` of its clean run's and only GPS readings
were refused."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

OUTLIERS = {"outlier_rate": 0.05, "outlier_m": [50.0, 500.0]}
LIMIT = 1.5


def _scenarios(folder: Path) -> dict[str, tuple[str, str]]:
    """The demo as it is and with outliers on its GPS, as scenario files of the
    batch: kind -> (file, scenario name)."""
    from allsource.sim.scenario import load_scenario
    sc = load_scenario("demo")
    bad = sc.model_copy(update={"name": f"{sc.name} with GPS outliers", "sensors": [
        s.model_copy(update={"sim": s.sim.model_copy(update={"truth": {**s.sim.truth, **OUTLIERS}})})
        if s.id == "gps" else s for s in sc.sensors]})
    folder.mkdir(parents=True, exist_ok=True)
    files = {}
    for kind, s in (("clean", sc), ("outliers", bad)):
        files[kind] = (f"demo_{kind}.yaml", s.name)
        (folder / files[kind][0]).write_text(yaml.safe_dump(s.model_dump(mode="json"), sort_keys=False))
    return files


def run_gate_sweep(seeds: str | list[int] = "11-20", out: str | Path = "runs/gnss_outliers",
                   duration_s: float | None = None, workers: int | None = None, limit: float = LIMIT,
                   echo=None) -> dict:
    from allsource.batch import code_version, expand, parse_plan, run_batch
    out = Path(out)
    files = _scenarios(out)
    inputs = [{"scenario": f, "seeds": seeds, **({"duration_s": duration_s} if duration_s else {})}
              for f, _ in files.values()]
    plan = parse_plan({"name": "GNSS outliers, the gate alone", "inputs": inputs, "settings": {"report": False}})
    seeds = list(plan.inputs[0].seeds)   # a range such as "11-20" as the plan reads it
    res = run_batch(expand(plan, out, code_version()), out, plan.name, workers=workers,
                    progress=echo is not None)
    if res.failed:
        raise RuntimeError(f"runs failed: {[(r['input'], r['failure']) for r in res.failed]}")
    kind_of = {name: kind for kind, (_, name) in files.items()}
    by = {(kind_of[r["input"].rsplit(" seed ", 1)[0]], r["seed"]): r for r in res.rows}
    rows = []
    for seed in seeds:
        clean, bad = by[("clean", seed)], by[("outliers", seed)]
        refused = json.loads(bad["rejections_by_sensor"])
        row = {"seed": seed, "rms_clean_m": clean["rms_m"], "rms_outliers_m": bad["rms_m"],
               "ratio": bad["rms_m"] / clean["rms_m"], "refused": refused,
               "refused_clean": json.loads(clean["rejections_by_sensor"])}
        row["passed"] = row["ratio"] <= limit and set(refused) <= {"gps"}
        rows.append(row)
        if echo:
            echo(f"seed {seed}: RMS {row['rms_clean_m']:.3f} m clean, {row['rms_outliers_m']:.3f} m with "
                 f"outliers ({row['ratio']:.3f}x); refused {refused}")
    ratios = [r["ratio"] for r in rows]
    return {"seeds": rows, "limit": limit, "passed": sum(r["passed"] for r in rows),
            "ratio_min": min(ratios), "ratio_max": max(ratios), "outliers": OUTLIERS,
            "batch": str(res.paths["summary"])}
