"""`allsource bench --real`: every available real data set, one table.

Each case converts a data set (datasets/), runs the estimator over it in
arrival order (runner.run), and evaluates the smoothed trajectory the way evo
does (evaluation/align.py): the reference interpolated at the estimate's
state times, SE(3) (Umeyama, no scale) alignment when the reference lives in
another frame, else none; the alignment used is in the table. Writes
docs/benchmarks.md with the command that produced it. Cases whose data are
absent are listed as skipped with the reason.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import platform
import sys
import time

from allsource.progress import progress_bar
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


@dataclass
class CaseResult:
    case: str
    dataset: str
    sensors: list[str]
    duration_s: float
    alignment: str
    ate_rms_m: float
    ate_median_m: float
    ate_p90_m: float
    online_rms_m: float | None
    rpe: str
    run_s: float
    rtf: float
    states: int
    rejections: dict
    extra: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def _flat(p, dims: int):
    p = np.asarray(p, float).copy()
    if dims == 2:
        p[:, 2] = 0.0
    return p


def evaluate_run(res, truth, align: str, dims: int = 3, rpe_delta_m: float | None = None):
    """(ATE of the smoothed trajectory, ATE of the per-update solutions or None,
    RPE string) for a runner.RunResult against a datasets GroundTruth."""
    from allsource.evaluation.align import EvaluationError, ate_interpolated, rpe_per_distance
    t, p, _ = res.smoothed()
    a, al = ate_interpolated(t, _flat(p, dims), truth.t, _flat(truth.p, dims), align)
    online = None
    if res.solutions:
        to, po, _, _ = res.online()
        try:
            online = ate_interpolated(to, _flat(po, dims), truth.t, _flat(truth.p, dims), align)[0].rms_m
        except EvaluationError:
            online = None
    rpe = ""
    if rpe_delta_m:
        inside = (t >= truth.t[0]) & (t <= truth.t[-1])
        ref = np.column_stack([np.interp(t[inside], truth.t, truth.p[:, i]) for i in range(3)])
        try:
            r = rpe_per_distance(al.apply(_flat(p[inside], dims)), _flat(ref, dims), rpe_delta_m)
            rpe = f"{r.rms_m:.2f} m / {rpe_delta_m:g} m ({r.rms_percent:.1f} %, n={r.n})"
        except EvaluationError as e:
            rpe = f"n/a ({e})"
    return a, online, rpe


def _case(case: str, name: str, load_kw: dict, align: str, dims: int = 3, rpe_delta_m=None,
          post=None) -> CaseResult:
    from allsource import datasets
    from allsource.runner import run
    ds = datasets.load(name, **load_kw)
    res = run(ds.rig, ds.measurements)
    a, online, rpe = evaluate_run(res, ds.truth, align, dims, rpe_delta_m)
    dur = ds.duration_s
    cr = CaseResult(case, name, ds.sensor_ids(), round(dur, 1),
                    a.alignment + (" (horizontal)" if dims == 2 else ""), a.rms_m, a.median_m, a.p90_m,
                    online, rpe, res.wall_s, dur / res.wall_s if res.wall_s > 0 else float("inf"),
                    len(res.trajectory), dict(res.rejections), notes=list(ds.notes))
    if post is not None:
        post(cr, ds, res)
    return cr


# ---------------------------------------------------------------- per data set extras
def _kitti_heldout(cr: CaseResult, ds, res) -> None:
    """Error at the held-out GPS fixes (same frame as the estimate: no alignment),
    the estimate interpolated at their times (cubic Hermite with the velocities)."""
    from allsource.evaluation.align import interpolate_positions
    tr = res.trajectory
    t = np.array([x[0] for x in tr])
    p = np.array([x[1].translation() for x in tr])
    v = np.array([x[2] for x in tr])
    th, ph = ds.extra["heldout"]
    m = (th >= t[0]) & (th <= t[-1])
    e = np.linalg.norm(interpolate_positions(th[m], t, p, v) - ph[m], axis=1)
    cr.extra["heldout_fixes"] = {"n": int(m.sum()), "rms_m": float(np.sqrt(np.mean(e ** 2))),
                                 "median_m": float(np.median(e)), "p90_m": float(np.percentile(e, 90)),
                                 "max_m": float(e.max())}
    cr.extra["runs_to_end"] = bool(t[-1] >= ds.truth.t[-1] - 2.0)
    # the baseline the test compares with: a cubic spline through the used fixes; and
    # every fix (used and held out) against the ground truth after SE(3)
    from scipy.interpolate import CubicSpline
    from allsource.evaluation.align import ate_interpolated
    used = [x for x in ds.measurements if x.sensor_id == "gps"]
    tu, pu = np.array([x.t_valid for x in used]), np.array([x.value[:3] for x in used])
    inside = (th >= tu[0]) & (th <= tu[-1])
    es = np.linalg.norm(CubicSpline(tu, pu)(th[inside]) - ph[inside], axis=1)
    cr.extra["heldout_fixes"]["spline_through_used_rms_m"] = float(np.sqrt(np.mean(es ** 2)))
    order = np.argsort(np.r_[tu, th])
    cr.extra["fixes_vs_truth_rms_m"] = ate_interpolated(np.r_[tu, th][order], np.vstack([pu, ph])[order],
                                                        ds.truth.t, ds.truth.p, "se3")[0].rms_m


def _comma_fixes(cr: CaseResult, ds, res) -> None:
    """The u-blox fixes alone against the same reference, same alignment kind."""
    from allsource.evaluation.align import ate_interpolated
    tf, pf = ds.extra["fixes"]
    kind = "se3" if cr.alignment.startswith("SE3") else "none"
    a, _ = ate_interpolated(tf, pf, ds.truth.t, ds.truth.p, kind)
    cr.extra["gnss_fixes_alone"] = {"n": a.n, "rms_m": a.rms_m, "median_m": a.median_m, "p90_m": a.p90_m,
                                    "alignment": a.alignment}
    t, p, _ = res.smoothed()
    f2, _ = ate_interpolated(t, _flat(p, 2), ds.truth.t, _flat(ds.truth.p, 2), kind)
    g2, _ = ate_interpolated(tf, _flat(pf, 2), ds.truth.t, _flat(ds.truth.p, 2), kind)
    cr.extra["horizontal"] = {"fused_rms_m": f2.rms_m, "fixes_rms_m": g2.rms_m}
    yaw = [x.value[0] for x in ds.measurements if x.sensor_id == "compass"]
    if yaw:
        cr.extra["compass_median_yaw_deg"] = float(np.degrees(np.median(yaw)))


def _plaza_after_calibration(cr: CaseResult, ds, res) -> None:
    """The error after the segment whose ground truth calibrated the ranges."""
    from allsource.evaluation.align import ate_interpolated
    t, p, _ = res.smoothed()
    after = t > ds.extra["t_calib_end"]
    if after.sum() >= 3 and ds.extra["t_calib_end"] > t[0]:
        a, _ = ate_interpolated(t[after], _flat(p[after], 2), ds.truth.t, _flat(ds.truth.p, 2), "none")
        cr.extra["after_calibration"] = {"t_from": ds.extra["t_calib_end"], "rms_m": a.rms_m,
                                         "median_m": a.median_m, "p90_m": a.p90_m}


def gtsam_kitti_example(gps_skip: int = 10, first_gps_pose: int = 1) -> dict:
    """Run gtsam's own examples/IMUKittiExampleGPS.py (from the installed
    wheel) on the same data and report how it ends."""
    import gtsam
    try:
        from gtsam.examples import IMUKittiExampleGPS as ex
    except ImportError as e:
        return {"status": f"not available: {e}"}
    cal, imu, gps = None, None, None
    t0 = time.perf_counter()
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            cal, imu, gps = ex.loadKittiData()
            nm = gtsam.noiseModel
            ex.optimize(gps, imu, nm.Diagonal.Precisions(np.asarray([0, 0, 0, 1, 1, 1], float)),
                        nm.Diagonal.Sigmas(np.ones(3) * 1000.0),
                        nm.Diagonal.Sigmas(np.asarray([0.1] * 3 + [5.00e-05] * 3)),
                        nm.Diagonal.Precisions(np.asarray([0, 0, 0] + [1.0 / 0.07] * 3)),
                        cal, first_gps_pose, gps_skip)
        status = "ran to the end"
    except Exception as e:  # the example's failure is what we report
        import re
        msg = " ".join(str(e).split())
        sym = re.search(r"\(Symbol: (\w+)\)", msg)
        status = f"{type(e).__name__}: {msg.split(' while working')[0].strip()}" + (
            f" near {sym.group(1)}" if sym else "")
    from importlib.metadata import version
    return {"status": status, "wall_s": time.perf_counter() - t0, "gtsam": version("gtsam")}


def comma_selection(max_sensors: int | None = 3, window_s: float = 20.0) -> dict:
    """The sensor selection (selection/, paper IV) on comma2k19's four sensors:
    ranking, the ternary tree with each node's observability index and predicted
    drift over the first window, the choice; then the chosen subset over the
    whole minute against the reference (SE(3)), beside all four sensors."""
    from allsource.datasets.comma2k19 import load_comma2k19
    from allsource.evaluation.align import ate_interpolated
    from allsource.runner import run
    from allsource.selection.budget import Budget
    from allsource.selection.config import SelectionConfig
    from allsource.selection.select import select_sensors
    ds = load_comma2k19()
    cfg = SelectionConfig(window_s=window_s, executor="serial", budget=Budget(max_sensors=max_sensors))
    w = time.perf_counter()
    sel = select_sensors(ds.rig, ds.measurements, cfg, evaluate_all=True)
    wall = time.perf_counter() - w
    levels = []
    for lv in sel.levels:
        rows = []
        for n in lv:
            e = sel.eval_of(n)
            rows.append({"sensors": list(n.sensors), "parents": [list(p) for p in n.parents],
                         "index": None if e is None else e.index,
                         "drift_mps": None if e is None else e.drift_mps,
                         # a located candidate: within budget, no within-budget superset
                         "within_budget": list(n.sensors) in [list(c) for c in sel.candidates]})
        levels.append(rows)
    runs = {}
    for sub in {tuple(sel.chosen), tuple(s.id for s in ds.rig.sensors)}:
        r = run(ds.rig.with_sensors(sub), [m for m in ds.measurements if m.sensor_id in sub])
        t, p, _ = r.smoothed()
        runs[", ".join(sub)] = ate_interpolated(t, p, ds.truth.t, ds.truth.p, "se3")[0].rms_m
    return {"summary": sel.summary(), "ranking": [r.id for r in sel.ranking], "levels": levels,
            "chosen": list(sel.chosen), "reason": sel.reason, "budget": cfg.budget.describe(),
            "window_s": window_s, "selection_wall_s": wall, "ate_rms_m": runs}


# ---------------------------------------------------------------- the cases
def cases(quick: bool = False):
    """(case label, data set, loader kwargs, alignment, dims, rpe delta m, post)."""
    q = {"duration_s": 120.0} if quick else {}
    m3500_s = 120.0 if quick else 600.0
    return [
        ("KITTI 00 IMU+GPS (1 fix in 10)", "kitti00", dict(q), "se3", 3, 100.0, _kitti_heldout),
        ("KITTI 00 IMU+GPS (1 fix in 10), IMU noise x2 accel, x5.7 gyro", "kitti00",
         {**q, "imu_noise": {"accel_noise_density": 0.02, "gyro_noise_density": 0.001}}, "se3", 3, 100.0,
         _kitti_heldout),
        ("Plaza 1 odometry+ranges", "plaza1", dict(q), "none", 2, 10.0, _plaza_after_calibration),
        ("Plaza 1 odometry+ranges, Huber", "plaza1", {**q, "robust": "huber"}, "none", 2, 10.0,
         _plaza_after_calibration),
        ("Plaza 1 raw ranges (not calibrated), Huber", "plaza1",
         {**q, "robust": "huber", "range_calibration": None}, "none", 2, 10.0, None),
        ("Plaza 2 odometry+ranges", "plaza2", dict(q), "none", 2, 10.0, _plaza_after_calibration),
        ("comma2k19 IMU+GNSS+speed+compass", "comma2k19", {}, "se3", 3, 100.0, _comma_fixes),
        ("comma2k19 IMU+GNSS+speed+compass (no alignment)", "comma2k19", {}, "none", 3, 100.0, _comma_fixes),
        # the first 600 s, as tests/test_datasets.py runs it (plain least squares vs Cauchy)
        (f"libRSF M3500 heavy-tailed ranges, first {m3500_s:.0f} s", "m3500_heavy_tailed",
         {"duration_s": m3500_s}, "none", 2, 10.0, None),
        (f"libRSF M3500 heavy-tailed ranges, first {m3500_s:.0f} s, Cauchy", "m3500_heavy_tailed",
         {"duration_s": m3500_s, "robust": "cauchy"}, "none", 2, 10.0, None),
        ("EuRoC V1_01 IMU+camera (camera issue protocol: after the standstill, 5 Hz frames)", "euroc_v101",
         {"start": "after_standstill", "frame_step": 4, **({"duration_s": 10.0} if quick else {})},
         "se3", 3, 1.0, None),
    ]


def _one_case(label, name, kw, align, dims, delta, post, results, skipped, echo) -> None:
    from allsource.datasets.paths import DatasetNotFound
    if echo:
        echo(f"real data: {label} ...")
    try:
        results.append(_case(label, name, kw, align, dims, delta, post))
        log.info("%s: ATE %.3f m in %.1f s", label, results[-1].ate_rms_m, results[-1].run_s)
        if echo:
            echo(f"real data: {label}: ATE {results[-1].ate_rms_m:.3f} m in {results[-1].run_s:.1f} s")
    except (DatasetNotFound, FileNotFoundError) as e:
        skipped.append({"case": label, "reason": str(e)})
    except Exception as e:  # one broken case must not hide the others
        log.exception("case %s failed", label)
        skipped.append({"case": label, "reason": f"failed: {type(e).__name__}: {e}"})


def run_real_bench(out_md: str | Path | None = None, only: list[str] | None = None,
                   quick: bool = False, command: str | None = None, kitti_example: bool = True,
                   selection_case: bool = True, echo=None) -> dict:
    """Run every available case; write the markdown table to out_md if given (never into
    docs/ unasked); return a JSON-able dict."""
    results, skipped = [], []
    todo = [c for c in cases(quick) if not only or c[1] in only or c[0] in only]
    with progress_bar("real data sets", len(todo), enabled=echo is not None) as bar:
        for i, (label, name, kw, align, dims, delta, post) in enumerate(todo):
            bar(i)
            _one_case(label, name, kw, align, dims, delta, post, results, skipped, echo)
    example = gtsam_kitti_example() if kitti_example and (not only or "kitti00" in only) else None
    selection = None
    if selection_case and (not only or "comma2k19" in only):
        try:
            selection = comma_selection()
        except Exception as e:  # reported, not hidden
            log.exception("selection on comma2k19 failed")
            selection = {"error": f"{type(e).__name__}: {e}"}
    report = {"command": command or _command(), "platform": platform.platform(),
              "python": sys.version.split()[0], "cases": [asdict(r) for r in results],
              "skipped": skipped, "gtsam_kitti_example": example, "comma_selection": selection}
    if out_md:
        p = Path(out_md)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(markdown(report))
    return report


def _command() -> str:
    return "allsource bench --real"


def _f(x, nd=3):
    return "-" if x is None else f"{x:.{nd}f}"


def markdown(report: dict) -> str:
    lines = ["# Real-data benchmarks", "",
             f"Produced by `{report['command']}` on {report['platform']}, Python {report['python']}",
             f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). Run times are wall-clock on a",
             "shared machine; the real-time factor is data duration / run time.", "",
             "ATE: position error of the smoothed trajectory (every state), the reference",
             "interpolated at the state times; `online` is the RMS of the per-update solutions.", "",
             "| case | sensors | duration s | alignment | ATE RMS m | median m | p90 m | online RMS m "
             "| relative error | run s | RTF |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in report["cases"]:
        lines.append(f"| {c['case']} | {', '.join(c['sensors'])} | {c['duration_s']:.0f} | {c['alignment']} "
                     f"| {_f(c['ate_rms_m'])} | {_f(c['ate_median_m'])} | {_f(c['ate_p90_m'])} "
                     f"| {_f(c['online_rms_m'])} | {c['rpe']} | {c['run_s']:.1f} | {c['rtf']:.1f} |")
    lines.append("")
    for c in report["cases"]:
        ex = c.get("extra") or {}
        if "heldout_fixes" in ex:
            h = ex["heldout_fixes"]
            lines.append(f"- {c['case']}: error at the {h['n']} held-out GPS fixes (no alignment): RMS "
                         f"{h['rms_m']:.3f} m, median {h['median_m']:.3f} m, p90 {h['p90_m']:.3f} m, max "
                         f"{h['max_m']:.3f} m (a spline through the used fixes: RMS "
                         f"{h['spline_through_used_rms_m']:.3f} m); runs to the end: {ex.get('runs_to_end')}; "
                         f"every fix against the ground truth (SE(3)): RMS {ex['fixes_vs_truth_rms_m']:.3f} m.")
        if "gnss_fixes_alone" in ex:
            g = ex["gnss_fixes_alone"]
            lines.append(f"- {c['case']}: the u-blox fixes alone, same reference and alignment kind: "
                         f"RMS {g['rms_m']:.3f} m, median {g['median_m']:.3f} m, p90 {g['p90_m']:.3f} m "
                         f"(fused: {c['ate_rms_m']:.3f} m, {c['ate_rms_m'] / g['rms_m']:.2f} of it).")
        if "horizontal" in ex:
            h = ex["horizontal"]
            lines.append(f"- {c['case']}: horizontal only: fused {h['fused_rms_m']:.3f} m, fixes alone "
                         f"{h['fixes_rms_m']:.3f} m ({h['fused_rms_m'] / h['fixes_rms_m']:.2f} of it).")
        if "compass_median_yaw_deg" in ex:
            lines.append(f"- {c['case']}: the calibrated compass's median ENU yaw: "
                         f"{ex['compass_median_yaw_deg']:.1f} deg.")
        if "after_calibration" in ex:
            h = ex["after_calibration"]
            lines.append(f"- {c['case']}: after the range-calibration segment (t > {h['t_from']:.0f} s): "
                         f"RMS {h['rms_m']:.3f} m, median {h['median_m']:.3f} m, p90 {h['p90_m']:.3f} m.")
        if c["dataset"] == "kitti00" and c.get("online_rms_m"):
            lines.append(f"- {c['case']}: the online figure is the newest state at each 1 Hz update, "
                         "dead-reckoned on the IMU for up to 10 s since the last used fix.")
        if c.get("rejections"):
            lines.append(f"- {c['case']}: rejected readings {json.dumps(c['rejections'])}.")
        for n in c.get("notes", []):
            lines.append(f"- {c['case']}: {n}.")
    ex = report.get("gtsam_kitti_example")
    if ex:
        lines += ["", f"gtsam {ex.get('gtsam', '')} `examples/IMUKittiExampleGPS.py` on the same data, "
                      f"same protocol: {ex['status']}."]
    sel = report.get("comma_selection")
    if sel and "error" not in sel:
        lines += ["", f"## Sensor selection on comma2k19 ({sel['budget']}, window {sel['window_s']:g} s)", "",
                  "```", sel["summary"], "```", "", "| level | node | parents | index | drift m/s | candidate |",
                  "|---|---|---|---|---|---|"]
        for i, lv in enumerate(sel["levels"], start=1):
            for n in lv:
                par = "; ".join("{" + ", ".join(p) + "}" for p in n["parents"]) or "-"
                idx = "-" if n["index"] is None else f"{n['index']:.3g}"
                lines.append(f"| {i} | {{{', '.join(n['sensors'])}}} | {par} | {idx} "
                             f"| {_f(n['drift_mps'], 4)} | {'yes' if n['within_budget'] else 'no'} |")
        lines += ["", "Candidates are the within-budget nodes with no within-budget superset in the tree.",
                  "", "ATE RMS over the whole minute (SE(3)): " + "; ".join(
            f"{{{k}}} {v:.3f} m" for k, v in sel["ate_rms_m"].items())
            + f". Selection took {sel['selection_wall_s']:.1f} s."]
    elif sel:
        lines += ["", f"Sensor selection on comma2k19 failed: {sel['error']}"]
    if report["skipped"]:
        lines += ["", "Skipped:"] + [f"- {s['case']}: {s['reason']}" for s in report["skipped"]]
    return "\n".join(lines) + "\n"


def _gnss_errors(t, p, truth, C=None) -> dict:
    e = p - np.column_stack([np.interp(t, truth.t, truth.p[:, i]) for i in range(3)])
    h, d = np.linalg.norm(e[:, :2], axis=1), np.linalg.norm(e, axis=1)
    out = {"epochs": int(len(t))}
    for name, x in (("2d", h), ("3d", d)):
        out[name] = {"rms_m": float(np.sqrt(np.mean(x ** 2))), "median_m": float(np.median(x)),
                     "p95_m": float(np.percentile(x, 95))}
    if C is not None:
        sig = np.sqrt(np.einsum("nii->ni", np.asarray(C)))
        out["cover_3sigma_enu"] = [float(c) for c in np.mean(np.abs(e) <= 3 * sig, axis=0)]
    return out


def run_gnss_bench(echo=print) -> dict:
    """UrbanNav TST 2020 (static u-blox, urban canyon, surveyed point): the
    per-epoch WLS fix, pseudo-ranges + Doppler with Gaussian noise, and with
    the adaptive mixture; errors per epoch, 3-sigma coverage, real-time factor."""
    from allsource.datasets.rinex import load_urbannav_tst
    from allsource.runner import run
    rep = {}
    for label, mix in (("gaussian", None), ("mixture", True)):
        ds = load_urbannav_tst(mixture=mix)
        if "wls" not in rep:
            tw, pw = ds.extra["wls"]
            rep["wls"] = _gnss_errors(tw, pw, ds.truth, ds.extra["wls_cov"])
        w = time.perf_counter()
        res = run(ds.rig, ds.measurements)
        wall = time.perf_counter() - w
        t, p, _, C = res.online()
        rep[label] = {**_gnss_errors(t, p, ds.truth, C), "real_time_factor": float((t[-1] - t[0]) / wall),
                      "rejections": dict(res.rejections)}
    for k, v in rep.items():
        echo(f"{k}: 2D RMS {v['2d']['rms_m']:.2f} / median {v['2d']['median_m']:.2f} / p95 {v['2d']['p95_m']:.2f} m, "
             f"3D {v['3d']['rms_m']:.2f} / {v['3d']['median_m']:.2f} / {v['3d']['p95_m']:.2f} m, 3-sigma cover "
             f"E/N/U {' / '.join(f'{100 * c:.1f}' for c in v['cover_3sigma_enu'])} %"
             + (f", real-time factor {v['real_time_factor']:.0f}" if "real_time_factor" in v else ""))
    return rep
