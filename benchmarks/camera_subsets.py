"""`allsource bench --camera-subsets`: every subset of Scenario 1's sensors that
holds the IMU and at least one camera, under the fixed lag and the full
history, with the integrity monitor's verdict.

A subset passes when its online RMS under the fixed lag is at most 3x the
full history's, or when the monitor flagged it within 10 s of going wrong.
"Going wrong" is judged from the truth: the first of 3 updates in a row whose
online position error lies beyond 3 sigma of its reported covariance (a
Mahalanobis distance above 3). The flag's time is that of the first solution
that carries it (`Solution.t`, the state's time).
"""

from __future__ import annotations

import itertools
import time

import numpy as np

from allsource.evaluation.metrics import Reference, position_errors
from allsource.runner import run
from allsource.sim.scenario import simulate

from .bench import _scenario, _with_smoother

RMS_RATIO = 3.0   # the fixed lag's online RMS against the full history's
FLAG_WITHIN_S = 10.0
WRONG_SIGMAS, WRONG_UPDATES = 3.0, 3


def subsets(ids: list[str], motion: str, cameras: list[str]) -> list[tuple[str, ...]]:
    """The subsets of `ids` with `motion` and at least one camera, smallest first."""
    others = [i for i in ids if i != motion]
    out = []
    for n in range(1, len(others) + 1):
        for c in itertools.combinations(others, n):
            if any(x in cameras for x in c):
                out.append((motion,) + c)
    return out


def went_wrong(t: np.ndarray, e: np.ndarray, C: np.ndarray) -> float | None:
    """Time of the first of WRONG_UPDATES updates in a row beyond WRONG_SIGMAS (None: never)."""
    try:
        d = np.sqrt(np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e))
    except np.linalg.LinAlgError:
        d = np.full(len(t), np.inf)
    beyond = ~(d <= WRONG_SIGMAS)
    for i in range(len(t) - WRONG_UPDATES + 1):
        if beyond[i:i + WRONG_UPDATES].all():
            return float(t[i])
    return None


def one_run(rig, ms, ref: Reference, smoother: str) -> dict:
    t0 = time.perf_counter()
    res = run(_with_smoother(rig, smoother), ms)
    t, p, _, C = res.online()
    e = position_errors(t, p, ref)
    err = np.linalg.norm(e, axis=1)
    est = res.estimator
    flagged = next((s.t for s in res.solutions if s.health != "ok"), None)
    return {"rms_m": float(np.sqrt(np.mean(err ** 2))), "max_m": float(err.max()),
            "wrong_t": went_wrong(t, e, C), "health": est.health, "health_reason": est.health_reason,
            "health_since": est.health_since, "flagged_t": flagged, "failed_updates": len(est.failed_updates),
            "wall_s": time.perf_counter() - t0}


def verdict(fixed: dict, full: dict) -> dict:
    ok_rms = fixed["rms_m"] <= RMS_RATIO * full["rms_m"]
    in_time = (fixed["flagged_t"] is not None and fixed["wrong_t"] is not None
               and fixed["flagged_t"] - fixed["wrong_t"] <= FLAG_WITHIN_S)
    early = fixed["flagged_t"] is not None and fixed["wrong_t"] is None   # flagged, truth never left 3 sigma
    return {"rms_ratio": fixed["rms_m"] / full["rms_m"], "rms_ok": ok_rms,
            "flag_delay_s": (None if fixed["flagged_t"] is None or fixed["wrong_t"] is None
                             else fixed["flagged_t"] - fixed["wrong_t"]),
            "flag_in_time": in_time, "flag_without_error": early, "passed": ok_rms or in_time}


def run_camera_subsets(seed: int = 21, duration_s: float = 120.0, only: list[str] | None = None,
                       echo=print) -> dict:
    """The table; `only`: the subsets (comma-joined ids) to run, of those above."""
    sc = _scenario("scenario1", duration_s, seed)
    sim = simulate(sc)
    ids = [s.id for s in sim.rig.sensors]
    motion = next(s.id for s in sim.rig.sensors if s.type == "imu")
    cameras = [s.id for s in sim.rig.sensors if s.type == "camera"]
    ref = Reference.from_truth(sim.truth)
    rows = []
    for sub in subsets(ids, motion, cameras):
        if only is not None and ",".join(sub) not in only:
            continue
        rig = sim.rig.model_copy(update={"sensors": [s for s in sim.rig.sensors if s.id in sub]})
        ms = [m for m in sim.measurements if m.sensor_id in sub]
        row = {"sensors": list(sub), "fixed_lag": one_run(rig, ms, ref, "fixed_lag"),
               "full": one_run(rig, ms, ref, "full")}
        row.update(verdict(row["fixed_lag"], row["full"]))
        rows.append(row)
        echo(table_row(row))
    return {"scenario": "scenario1", "seed": seed, "duration_s": duration_s, "rows": rows,
            "passed": sum(r["passed"] for r in rows), "subsets": len(rows),
            "false_alarms": sum(r["flag_without_error"] for r in rows)}


HEADER = ("| sensors | online RMS fixed / full (m) | ratio | <= 3x | went wrong (s) | flagged (s) | "
          "within 10 s | pass |\n|---|---|---|---|---|---|---|---|")


def table_row(r: dict) -> str:
    f, g = r["fixed_lag"], r["full"]
    opt = lambda x: "-" if x is None else f"{x:.0f}"  # noqa: E731
    return (f"| {' + '.join(r['sensors'])} | {f['rms_m']:.3g} / {g['rms_m']:.3g} | {r['rms_ratio']:.2g} | "
            f"{'yes' if r['rms_ok'] else 'no'} | {opt(f['wrong_t'])} | {opt(f['flagged_t'])} | "
            f"{'yes' if r['flag_in_time'] else '-'} | {'yes' if r['passed'] else 'NO'} |")


def table(rep: dict) -> str:
    return "\n".join([HEADER] + [table_row(r) for r in rep["rows"]])
