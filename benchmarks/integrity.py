"""`allsource bench --integrity`: the integrity monitor on runs that are good:
whether it flagged them (a false alarm), how close each test came to its
bound, and what the monitor costs per update.

Per run: the online RMS, the share of updates whose position error lies
beyond 3 sigma of the reported covariance, the largest statistic of each test
as a fraction of its bound (residual, innovation, jump), and the monitor's
main-thread CPU per update against the update's own.
"""

from __future__ import annotations

import time

import numpy as np

from allsource.estimator import Estimator
from allsource.evaluation.metrics import Reference, position_errors
from allsource.sim.scenario import simulate

from .bench import _scenario

DEFAULT_RUNS = ("demo", "scenario1:21", "scenario1:22", "scenario1:23", "cameras:20:180")


def parse(spec: str) -> tuple[str, int | None, float | None]:
    """name[:seed[:duration_s]]"""
    parts = spec.split(":")
    return parts[0], int(parts[1]) if len(parts) > 1 else None, float(parts[2]) if len(parts) > 2 else None


def largest(solutions, bounds) -> dict[str, float]:
    """The largest statistic of each test over a run, as a fraction of its bound."""
    out = {"residual": 0.0, "innovation": 0.0, "jump": 0.0}
    for s in solutions:
        st = s.integrity
        out["residual"] = max([out["residual"], *(x / bounds.residual_chi2_dof for x in st["residual"].values())])
        out["innovation"] = max([out["innovation"],
                                 *(x / bounds.innovation_chi2_dof for x in st["innovation"].values())])
        if st["jump"] is not None:
            out["jump"] = max(out["jump"], st["jump"] / bounds.jump_chi2)
    return out


def _timed(check, spent: list[float]):
    def wrapped(sol, handles):
        c = time.thread_time()
        check(sol, handles)
        spent.append(time.thread_time() - c)
    return wrapped


def one_run(spec: str) -> dict:
    name, seed, duration = parse(spec)
    sim = simulate(_scenario(name, duration, seed))
    est = Estimator(sim.rig)
    spent: list[float] = []
    est.integrity.check = _timed(est.integrity.check, spent)
    sols = est.run(sim.measurements)
    t = np.array([s.t for s in sols])
    p = np.array([s.pose.translation() for s in sols])
    C = np.array([s.position_cov for s in sols])
    e = position_errors(t, p, Reference.from_truth(sim.truth))
    d = np.sqrt(np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e))
    cpu = np.array([s.cpu_s for s in sols])
    mon = np.array(spent[:len(sols)])
    return {"run": spec, "updates": len(sols), "rms_m": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))),
            "beyond_3_sigma": float(np.mean(~(d <= 3.0))), "health": est.health,
            "health_reason": est.health_reason, "health_since": est.health_since,
            "largest": largest(sols, est.cfg.integrity),
            "update_cpu_p50_ms": 1e3 * float(np.median(cpu)), "monitor_cpu_p50_ms": 1e3 * float(np.median(mon)),
            "monitor_share": float(mon.sum() / cpu.sum())}


HEADER = ("| run | updates | online RMS (m) | beyond 3 sigma | health | largest / bound: residual, innovation, "
          "jump | update CPU p50 (ms) | monitor p50 (ms) | monitor share |\n|---|---|---|---|---|---|---|---|---|")


def table_row(r: dict) -> str:
    lg = r["largest"]
    return (f"| {r['run']} | {r['updates']} | {r['rms_m']:.2f} | {100 * r['beyond_3_sigma']:.1f} % | "
            f"{r['health']} | {lg['residual']:.2f}, {lg['innovation']:.2f}, {lg['jump']:.2f} | "
            f"{r['update_cpu_p50_ms']:.1f} | {r['monitor_cpu_p50_ms']:.2f} | {100 * r['monitor_share']:.1f} % |")


def run_integrity(runs=DEFAULT_RUNS, echo=print) -> dict:
    rows = []
    for spec in runs:
        rows.append(one_run(spec))
        echo(table_row(rows[-1]))
    return {"rows": rows, "false_alarms": sum(r["health"] != "ok" for r in rows)}
