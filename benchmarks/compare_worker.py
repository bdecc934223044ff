"""One source tree's side of `benchmarks/compare.py`, run in its own process.

The same file is run against both trees (``PYTHONPATH=<tree>/src:<tree>``),
so it uses only what both have: `load_scenario`, `simulate`, `runner.run`,
`with_latency`, the contract's `run_contract` and the machine anchor (the
last two in `allsource/` or in the checkout's `benchmarks/`, whichever the
tree has). Writes one JSON object to the output file.

  python -P compare_worker.py TREE OUT online|checks [--duration S] [--contract N]
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

WORKLOADS = {"demo": None, "scenario1": 21}   # scenario -> seed (None: the file's)
LATENCY_S, LATENCY_SEED = 2.0, 1              # the delayed-delivery case of `allsource bench`


def own_allsource(tree: Path):
    """allsource as imported from this tree's src/, or exit naming where it came from."""
    import allsource
    here = Path(allsource.__file__).resolve()
    if not here.is_relative_to((tree / "src").resolve()):
        sys.exit(f"compare_worker: allsource imported from {here}, not from {tree / 'src'}")
    return here


def first_module(*names: str):
    """The first of the modules that imports (the tree's old or new home of it)."""
    for name in names:
        try:
            return importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name is None or not (name == e.name or name.startswith(e.name + ".")):
                raise   # the module exists but something it imports does not
    sys.exit(f"compare_worker: none of {', '.join(names)} imports")


def anchor_ms(module) -> float:
    return float(module.machine_anchor()["update_cpu_p50_ms"])


def scenario(name: str, duration_s: float | None):
    from allsource.sim.scenario import load_scenario
    sc = load_scenario(name)
    upd = {} if WORKLOADS[name] is None else {"seed": WORKLOADS[name]}
    if duration_s is not None:
        upd["route"] = sc.route.model_copy(update={"duration_s": float(duration_s)})
    return sc.model_copy(update=upd)


def online(duration_s: float | None) -> dict:
    """Each workload's online solutions and per-update CPU."""
    from allsource.runner import run
    from allsource.sim.scenario import simulate
    out = {}
    for name in WORKLOADS:
        sim = simulate(scenario(name, duration_s))
        res = run(sim.rig, sim.measurements)
        s = res.solutions
        out[name] = {"t_update": [x.t_update for x in s], "t": [x.t for x in s],
                     "p": [x.pose.translation().tolist() for x in s],
                     "cov": [x.position_cov.tolist() for x in s], "cpu_s": [x.cpu_s for x in s]}
    return out


def delayed(duration_s: float | None) -> dict:
    """The demo's sensors in order and with latency: their batch trajectories."""
    from allsource.runner import run
    from allsource.sim.delivery import with_latency
    from allsource.sim.scenario import simulate
    sim = simulate(scenario("demo", duration_s))
    out = {"sensors": [s.id for s in sim.rig.sensors], "max_latency_s": LATENCY_S}
    for key, late in (("in_order", False), ("delayed", True)):
        res = run(*with_latency(sim.rig, sim.measurements, LATENCY_S, seed=LATENCY_SEED, delayed=late))
        traj = res.estimator.trajectory(batch=True)
        out[key] = {"t": [t for t, _, _ in traj], "p": [pose.translation().tolist() for _, pose, _ in traj],
                    "rejections": sum(res.rejections.values())}
    return out


def checks(duration_s: float | None, contract_n: int) -> dict:
    contract = first_module("benchmarks.contract", "allsource.contract")
    rep = contract.run_contract(contract_n, 0)
    rep["module"] = contract.__name__
    return {"delayed": delayed(duration_s), "contract": rep}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("tree", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("job", choices=["online", "checks"])
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--contract", type=int, default=1000)
    a = ap.parse_args()
    where = own_allsource(a.tree)
    print(f"allsource from {where}", file=sys.stderr)
    anchor = first_module("benchmarks.bench_raw", "allsource.bench_raw")
    before, t0 = anchor_ms(anchor), time.perf_counter()
    result = {"workloads": online(a.duration)} if a.job == "online" else checks(a.duration, a.contract)
    result.update({"allsource_file": str(where), "anchor_module": anchor.__name__, "wall_s": time.perf_counter() - t0,
                   "anchor_before_ms": before, "anchor_after_ms": anchor_ms(anchor)})
    a.out.write_text(json.dumps(result))


if __name__ == "__main__":
    main()
