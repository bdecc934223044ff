"""Figures unchanged: the same workload through two source trees, in one run.

  python -m benchmarks.compare BASE_REV [--head REV_OR_DIR] [--out FILE] [--quick]

BASE_REV is checked out into a temporary git worktree (so is --head when it
is a revision; by default the head is this checkout as it is), and each tree
runs `compare_worker.py` in its own process with only its own `src/` (and
its `benchmarks/`) on the path. The checks:

- the demo and Scenario 1 seed 21: the same update times and online
  positions within 1e-9 m;
- the per-update CPU (`time.thread_time`, the Solution's `cpu_s`) of each:
  the head's p50 over the base's within 1.05, the median over rounds in which
  both trees run at once, one process each, so that both see the same shared
  machine (`--sequential`: one after the other, base, head, head, base, ...);
- the demo's sensors delivered in order and with up to 2 s of latency: the
  batch trajectories within 1e-6 m, in each tree;
- the input contract on 1000 random streams: none violating, in each tree.

Also recorded: each tree's own differences between its rounds, and the
machine anchor (`bench_raw.machine_anchor`, the tree's) before and after
each process. Writes every figure, each check's verdict and both trees'
commits as JSON (default benchmarks/results/<date>-compare-<base>-<head>.json),
a summary on stderr, and exits 1 when a check fails.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
WORKER = Path(__file__).with_name("compare_worker.py")
ONLINE_TOL_M = 1e-9
DELAYED_TOL_M = 1e-6
COST_LIMIT = 1.05
CONTRACT_STREAMS = 1000


class CompareError(RuntimeError):
    """A tree could not be checked out or its worker failed."""


def compare_online(a: dict, b: dict) -> dict:
    """Two trees' online solutions ({"t_update", "t", "p", "cov"}): the same
    update times, and the largest position and covariance differences."""
    n = (len(a["t"]), len(b["t"]))
    same_times = (n[0] == n[1] and np.array_equal(a["t_update"], b["t_update"])
                  and np.array_equal(a["t"], b["t"]))
    dp = dcov = float("inf")
    if n[0] == n[1] and n[0]:
        dp = float(np.max(np.linalg.norm(np.subtract(a["p"], b["p"]), axis=1)))
        dcov = float(np.max(np.abs(np.subtract(a["cov"], b["cov"]))))
    return {"updates": list(n), "same_times": bool(same_times), "max_dp_m": dp, "max_dcov_m2": dcov}


def online_passes(c: dict) -> bool:
    return c["same_times"] and c["max_dp_m"] <= ONLINE_TOL_M


def trajectory_difference(a: dict, b: dict) -> dict:
    """Two trajectories ({"t", "p"}) matched by state time (to 1 us): whether
    they hold the same states, and the largest position difference."""
    pa = {round(t, 6): p for t, p in zip(a["t"], a["p"])}
    pb = {round(t, 6): p for t, p in zip(b["t"], b["p"])}
    common = pa.keys() & pb.keys()
    d = [float(np.linalg.norm(np.subtract(pa[t], pb[t]))) for t in common]
    return {"states": [len(pa), len(pb)], "same_states": bool(common) and pa.keys() == pb.keys(),
            "max_dp_m": max(d) if d else float("inf")}


def cpu_ms(cpu_s) -> dict:
    x = 1e3 * np.asarray(cpu_s, float)
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99))} if x.size else {}


def cost_ratio(base: list[dict], head: list[dict]) -> dict:
    """Per-round {"p50", "p99", "anchor"} (ms) of each tree: the head's median
    over rounds over the base's, raw and with each round over its anchor (the
    mean of the anchor timed before and after the round, in its process)."""
    def med(rows, key, anchored=False):
        return float(np.median([r[key] / r["anchor"] if anchored else r[key] for r in rows]))
    return {"base_p50_ms": [r["p50"] for r in base], "head_p50_ms": [r["p50"] for r in head],
            "base_p99_ms": [r["p99"] for r in base], "head_p99_ms": [r["p99"] for r in head],
            "p50_ratio": med(head, "p50") / med(base, "p50"), "p99_ratio": med(head, "p99") / med(base, "p99"),
            "p50_ratio_anchored": med(head, "p50", True) / med(base, "p50", True)}


def verdict(name: str, value, threshold: str, passed: bool) -> dict:
    return {"check": name, "value": value, "threshold": threshold, "pass": bool(passed)}


@dataclass
class Tree:
    label: str    # base or head
    rev: str      # as given (a revision or a directory)
    path: Path
    commit: str
    dirty: bool

    @property
    def short(self) -> str:
        return self.commit[:7] + ("-dirty" if self.dirty else "")


def _git(path: Path, *args: str) -> str:
    r = subprocess.run(["git", "-C", str(path), *args], capture_output=True, text=True)
    if r.returncode:
        raise CompareError(f"git {' '.join(args)}: {r.stderr.strip()}")
    return r.stdout.strip()


def _tree(label: str, rev: str, path: Path) -> Tree:
    dirty = bool(_git(path, "status", "--porcelain", "--untracked-files=no"))
    return Tree(label, rev, path, _git(path, "rev-parse", "HEAD"), dirty)


@contextlib.contextmanager
def checked_out(base_rev: str, head: str | None):
    """(base, head) Trees; revisions in temporary worktrees, removed on exit."""
    tmp = Path(tempfile.mkdtemp(prefix="allsource-compare-"))
    added = []

    def worktree(label, rev):
        path = tmp / label
        _git(ROOT, "worktree", "add", "--detach", str(path), rev)
        added.append(path)
        return _tree(label, rev, path)
    try:
        base = worktree("base", base_rev)
        if head is None:
            yield base, _tree("head", "the working tree", ROOT)
        elif Path(head).is_dir():
            yield base, _tree("head", head, Path(head).resolve())
        else:
            yield base, worktree("head", head)
    finally:
        for path in added:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)],
                           capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)


def run_worker(tree: Tree, job: str, duration_s: float | None, contract_n: int) -> dict:
    """The worker on one tree in a fresh process (-P: nothing but PYTHONPATH
    ahead of the standard library, so the tree's own allsource is imported)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree.path / "src"), str(tree.path)]),
               PYTHONHASHSEED="0")
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "out.json"
        cmd = [sys.executable, "-P", str(WORKER), str(tree.path), str(out), job, "--contract", str(contract_n)]
        if duration_s is not None:
            cmd += ["--duration", str(duration_s)]
        r = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if r.returncode or not out.is_file():
            raise CompareError(f"the {tree.label} tree's worker ({job}) failed ({r.returncode}):\n"
                               + "\n".join(r.stderr.splitlines()[-30:]))
        res = json.loads(out.read_text())
    if not Path(res["allsource_file"]).is_relative_to((tree.path / "src").resolve()):
        raise CompareError(f"the {tree.label} worker imported allsource from {res['allsource_file']}")
    return res


def run_trees(trees: tuple[Tree, Tree], rounds: int, duration_s: float | None, contract_n: int, echo,
              paired: bool = True) -> dict:
    """The online runs, then each tree's delayed-delivery and contract checks:
    {label: {"online": [...], "checks": ...}}. `paired`: in each round both trees
    run at once, one process each (on a shared machine whose speed drifts, both
    see the same machine); else one after the other, alternated base, head,
    head, base, ... so that a drift favours neither."""
    runs = {t.label: {"online": []} for t in trees}
    for i in range(rounds):
        order = trees if i % 2 == 0 else trees[::-1]
        echo(f"round {i + 1} of {rounds}: " + (" and ".join(f"{t.label} ({t.short})" for t in order)
                                               + (" at once" if paired else ", one after the other"))
             + ": the demo and Scenario 1")
        if paired:
            with ThreadPoolExecutor(len(order)) as pool:
                done = list(pool.map(lambda t: run_worker(t, "online", duration_s, contract_n), order))
        else:
            done = [run_worker(t, "online", duration_s, contract_n) for t in order]
        for t, r in zip(order, done):
            runs[t.label]["online"].append(r)
            if not i:
                echo(f"  {t.label}: allsource from {r['allsource_file']}")
    for t in trees:
        echo(f"{t.label}: in-order against delayed delivery, the contract on {contract_n} streams")
        runs[t.label]["checks"] = run_worker(t, "checks", duration_s, contract_n)
    return runs


def _anchors(r: dict) -> dict:
    return {"module": r["anchor_module"], "before_ms": r["anchor_before_ms"], "after_ms": r["anchor_after_ms"]}


def evaluate(runs: dict, contract_n: int) -> dict:
    """The figures and the checks of run_trees' output."""
    out = {"online": {}, "cost": {}, "delayed": {}, "contract": {},
           "anchor_p50_ms": {k: {"online": [_anchors(x) for x in v["online"]], "checks": _anchors(v["checks"])}
                             for k, v in runs.items()}}
    an = [a[k] for v in out["anchor_p50_ms"].values() for a in [*v["online"], v["checks"]]
          for k in ("before_ms", "after_ms")]
    out["anchor_range_ms"] = [min(an), max(an)]
    checks = []
    for name in runs["base"]["online"][0]["workloads"]:
        sols = {k: [x["workloads"][name] for x in v["online"]] for k, v in runs.items()}
        out["online"][name] = c = compare_online(sols["base"][0], sols["head"][0])
        # each tree against its own first round: a run that is not repeatable shows here
        c["repeat_max_dp_m"] = {k: max([compare_online(v[0], x)["max_dp_m"] for x in v[1:]], default=0.0)
                                for k, v in sols.items()}
        checks.append(verdict(f"{name}: online positions", c["max_dp_m"],
                              f"<= {ONLINE_TOL_M:g} m, same update times", online_passes(c)))
        per_round = {k: [dict(cpu_ms(s["cpu_s"]), anchor=(x["anchor_before_ms"] + x["anchor_after_ms"]) / 2)
                         for s, x in zip(sols[k], v["online"])] for k, v in runs.items()}
        out["cost"][name] = cost = cost_ratio(per_round["base"], per_round["head"])
        checks.append(verdict(f"{name}: per-update CPU p50, head / base", cost["p50_ratio"],
                              f"<= {COST_LIMIT}", cost["p50_ratio"] <= COST_LIMIT))
    for k, v in runs.items():
        d = v["checks"]["delayed"]
        out["delayed"][k] = dd = dict(trajectory_difference(d["in_order"], d["delayed"]), sensors=d["sensors"],
                                      max_latency_s=d["max_latency_s"],
                                      rejections=[d["in_order"]["rejections"], d["delayed"]["rejections"]])
        checks.append(verdict(f"{k}: in-order against delayed", dd["max_dp_m"],
                              f"<= {DELAYED_TOL_M:g} m, same states",
                              dd["same_states"] and dd["max_dp_m"] <= DELAYED_TOL_M))
        c = v["checks"]["contract"]
        out["contract"][k] = {key: c[key] for key in ("module", "streams", "junk_readings", "violating_streams",
                                                      "examples", "wall_s")}
        checks.append(verdict(f"{k}: contract, violating streams", c["violating_streams"],
                              f"0 of {contract_n}", c["violating_streams"] == 0 and c["streams"] == contract_n))
    out["checks"] = checks
    out["pass"] = all(c["pass"] for c in checks)
    return out


def compare(base_rev: str, head: str | None = None, rounds: int = 3, duration_s: float | None = None,
            contract_n: int = CONTRACT_STREAMS, echo=lambda s: None, paired: bool = True) -> dict:
    """Check out the trees, run them and evaluate (see the module's doc)."""
    with checked_out(base_rev, head) as trees:
        runs = run_trees(trees, rounds, duration_s, contract_n, echo, paired)
    out = {t.label: {"rev": t.rev, "commit": t.commit, "dirty": t.dirty} for t in trees}
    out.update({"rounds": rounds, "paired": paired, "duration_s": duration_s,
                "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                            "processor": platform.processor() or platform.machine()}})
    out.update(evaluate(runs, contract_n))
    return out


def summary(res: dict) -> str:
    b, h = res["base"], res["head"]
    lines = [f"base {b['commit'][:10]} ({b['rev']}), head {h['commit'][:10]}{' + changes' if h['dirty'] else ''}"
             f" ({h['rev']}); {res['rounds']} round(s)"]
    for name, c in res["online"].items():
        cost = res["cost"][name]
        lines.append(f"{name}: {c['updates'][0]} / {c['updates'][1]} updates, "
                     f"{'same' if c['same_times'] else 'DIFFERENT'} times, max |dp| {c['max_dp_m']:.3g} m, "
                     f"max |dcov| {c['max_dcov_m2']:.3g} m2")
        lines.append(f"  per-update CPU p50 ms base {' '.join(f'{x:.2f}' for x in cost['base_p50_ms'])}, "
                     f"head {' '.join(f'{x:.2f}' for x in cost['head_p50_ms'])}: ratio {cost['p50_ratio']:.3f} "
                     f"(anchored {cost['p50_ratio_anchored']:.3f}; p99 {cost['p99_ratio']:.3f})")
    lo, hi = res["anchor_range_ms"]
    lines.append(f"machine anchor p50 {lo:.2f}-{hi:.2f} ms over the processes: the machine's speed varied "
                 f"{hi / lo:.2f}x during the run, which bounds what a cost ratio can tell")
    for c in res["checks"]:
        lines.append(f"{'pass' if c['pass'] else 'FAIL'}  {c['check']}: {c['value']:.4g} ({c['threshold']})")
    n_ok = sum(c["pass"] for c in res["checks"])
    lines.append(f"{'PASS' if res['pass'] else 'FAIL'}: {n_ok} of {len(res['checks'])} checks")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.compare", description=__doc__.split("\n")[0])
    ap.add_argument("base", help="the revision to compare against")
    ap.add_argument("--head", help="a revision or a source tree (default: this checkout as it is)")
    ap.add_argument("--out", type=Path, help="the JSON (default benchmarks/results/<date>-compare-<base>-<head>.json)")
    ap.add_argument("--quick", action="store_true", help="one round instead of --rounds")
    ap.add_argument("--sequential", action="store_true",
                    help="run the two trees one after the other in each round (default: at once, one process each)")
    ap.add_argument("--rounds", type=int, default=3, help="alternated rounds for the cost figure (at least 2)")
    ap.add_argument("--duration", type=float, help="shorten both routes to this many seconds")
    ap.add_argument("--contract", type=int, default=CONTRACT_STREAMS, help="random streams for the contract")
    a = ap.parse_args(argv)
    if not a.quick and a.rounds < 2:
        ap.error("--rounds must be at least 2 (or --quick for one)")
    rounds = 1 if a.quick else a.rounds

    def echo(s):
        print(s, file=sys.stderr, flush=True)
    try:
        res = compare(a.base, a.head, rounds, a.duration, a.contract, echo, paired=not a.sequential)
    except CompareError as e:
        echo(f"compare: {e}")
        return 2
    res["command"] = " ".join(["python -m benchmarks.compare", *(argv if argv is not None else sys.argv[1:])])
    res["date"] = datetime.date.today().isoformat()
    head = res["head"]["commit"][:7] + ("-dirty" if res["head"]["dirty"] else "")
    out = a.out or ROOT / "benchmarks" / "results" / f"{res['date']}-compare-{res['base']['commit'][:7]}-{head}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    echo(summary(res))
    echo(f"written: {out}")
    return 0 if res["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
