"""`allsource report RUN_DIR`: one self-contained HTML page of a run.

Interactive Plotly figures with plotly.js embedded (about 4.8 MB, works
offline): the trajectory from above, the online error with its 3-sigma
bounds per axis and the NEES (when there is a truth), each sensor's accepted
and rejected readings, the update latency, and for a selection run the
ternary tree of every re-selection; a banner at the top when the integrity
monitor flagged the run, with the time it started. Reads what `allsource run` writes:
solutions.csv, estimate.tum, run.json (optional) and a TUM truth.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from ..trajectory_io import read_solutions_csv, read_tum
from .metrics import Reference, consistency_warnings, error_stats, position_errors
from .run_record import read_run_record

# one colour per role, the same in every figure
TRUTH, ONLINE, SMOOTHED, BOUND = "#444444", "#d62728", "#1f77b4", "rgba(31,119,180,0.18)"
AXES = ("east", "north", "up")


class ReportError(ValueError):
    """A run folder the report cannot be made from."""


@dataclass
class RunFiles:
    """What a run folder holds, read."""
    t: np.ndarray          # per-update solutions
    p: np.ndarray
    C: np.ndarray          # 3x3 position covariance
    smoothed: tuple | None  # (t, p) of estimate.tum
    record: dict | None    # run.json
    truth: Reference | None

    @staticmethod
    def load(run_dir: Path, truth: Path | None = None) -> "RunFiles":
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise ReportError(f"{run_dir}: not a folder (give the --out folder of `allsource run`)")
        sol = run_dir / "solutions.csv"
        if not sol.exists():
            raise ReportError(f"{run_dir}: no solutions.csv (is this the --out folder of `allsource run`?)")
        try:
            t, p, _, _, C, _ = read_solutions_csv(sol)
        except (ValueError, KeyError, IndexError) as e:
            raise ReportError(f"{sol}: {e}") from e
        est = run_dir / "estimate.tum"
        smoothed = read_tum(est)[:2] if est.exists() else None
        rec_path = run_dir / "run.json"
        record = None
        if rec_path.exists():
            try:
                record = read_run_record(rec_path)
            except (ValueError, json.JSONDecodeError) as e:
                raise ReportError(f"{rec_path}: {e}") from e
        truth = truth if truth is not None else (run_dir / "truth.tum" if (run_dir / "truth.tum").exists()
                                                 else None)
        ref = None
        if truth is not None:
            try:
                tt, pt, Rt = read_tum(truth)
            except (OSError, ValueError) as e:
                raise ReportError(f"{truth}: {e}") from e
            ref = Reference(tt, pt, Rt)
        return RunFiles(t, p, C, smoothed, record, ref)


# ---------------------------------------------------------------- figures
def _layout(fig, title: str, height: int = 420):
    fig.update_layout(title=title, height=height, template="plotly_white",
                      margin=dict(l=60, r=20, t=50, b=45), legend=dict(orientation="h", y=-0.15))
    return fig


def fig_trajectory(rf: RunFiles):
    import plotly.graph_objects as go
    fig = go.Figure()
    # told apart at any zoom by colour, dash and marker, not by colour alone: at city scale the
    # three lie within a line's width of each other
    if rf.truth is not None:
        fig.add_trace(go.Scatter(x=rf.truth.p[:, 0], y=rf.truth.p[:, 1], name="truth (solid)", mode="lines",
                                 line=dict(color=TRUTH, width=4), opacity=0.45))
    if rf.smoothed is not None:
        fig.add_trace(go.Scatter(x=rf.smoothed[1][:, 0], y=rf.smoothed[1][:, 1], name="smoothed (dashed)",
                                 mode="lines", line=dict(color=SMOOTHED, width=2, dash="dash")))
    fig.add_trace(go.Scatter(x=rf.p[:, 0], y=rf.p[:, 1], name="online, per update (dotted, circles)",
                             mode="lines+markers", line=dict(color=ONLINE, width=1.5, dash="dot"),
                             marker=dict(size=5, symbol="circle-open", maxdisplayed=400),
                             customdata=rf.t, hovertemplate="t %{customdata:.1f} s<br>E %{x:.2f} m"
                             "<br>N %{y:.2f} m<extra>online</extra>"))
    fig.add_trace(go.Scatter(x=rf.p[:1, 0], y=rf.p[:1, 1], name="start", mode="markers",
                             marker=dict(symbol="star", size=14, color="#2ca02c")))
    _layout(fig, "Trajectory from above (east-north, metres)", 560)
    fig.update_xaxes(title="east (m)", showgrid=True)
    fig.update_yaxes(title="north (m)", scaleanchor="x", scaleratio=1, showgrid=True)
    return fig


def _online_errors(rf: RunFiles):
    inside = (rf.t >= rf.truth.t[0]) & (rf.t <= rf.truth.t[-1])
    t, e = rf.t[inside], position_errors(rf.t[inside], rf.p[inside], rf.truth)
    return t, e, rf.C[inside]


def fig_error(rf: RunFiles):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots
    t, e, C = _online_errors(rf)
    sig3 = 3 * np.sqrt(np.maximum(np.einsum("nii->ni", C), 0.0))
    fig = make_subplots(rows=3, cols=1, shared_xaxes=True, vertical_spacing=0.05,
                        subplot_titles=[f"{a} error (m)" for a in AXES])
    for i in range(3):
        first = i == 0
        fig.add_trace(go.Scatter(x=np.r_[t, t[::-1]], y=np.r_[sig3[:, i], -sig3[::-1, i]], fill="toself",
                                 fillcolor=BOUND, line=dict(width=0), name="±3σ (estimated)",
                                 legendgroup="b", showlegend=first, hoverinfo="skip"), i + 1, 1)
        fig.add_trace(go.Scatter(x=t, y=e[:, i], name="online error", mode="lines", legendgroup="e",
                                 showlegend=first, line=dict(color=ONLINE, width=1.2)), i + 1, 1)
        fig.update_yaxes(title=f"{AXES[i]} (m)", row=i + 1, col=1)
    fig.update_xaxes(title="time (s)", row=3, col=1)
    robust = {f"yaxis{'' if i == 0 else i + 1}.range": [-lim, lim] for i, lim in enumerate(robust_limits(e, sig3))}
    full = {f"yaxis{'' if i == 0 else i + 1}.autorange": True for i in range(3)}
    fig.update_layout(**{k.replace(".", "_"): v for k, v in robust.items()})
    fig.update_layout(updatemenus=[dict(type="buttons", direction="right", x=1.0, xanchor="right", y=1.09,
                                        yanchor="bottom", showactive=True, active=0, buttons=[
        dict(label=f"y: {ERROR_PCT:g} % of the errors", method="relayout", args=[robust]),
        dict(label="y: full range", method="relayout", args=[full])])])
    return _layout(fig, "Online position error with its 3-sigma bound, per axis", 640)


ERROR_PCT = 98.0   # the error panels' y-range holds this percentile of |error| ...
BOUND_PCT = 50.0   # ... and of the 3-sigma bound, per axis


def robust_limits(e: np.ndarray, sig3: np.ndarray) -> list[float]:
    """Half-height of each axis's error panel: the larger of the ERROR_PCT-th percentile of
    |error| and the median 3-sigma bound, plus a margin (at least 1 cm). The first seconds'
    wide bound (a loose prior's 25 m against a bag's 0.2 m errors, a tenth of a short run)
    no longer flattens the rest; the panel's button gives the full range."""
    if not len(e):
        return [1.0, 1.0, 1.0]
    return [float(1.15 * max(np.nanpercentile(np.abs(e[:, i]), ERROR_PCT), np.nanpercentile(sig3[:, i], BOUND_PCT),
                             0.01 / 1.15)) for i in range(3)]


def fig_nees(rf: RunFiles):
    import plotly.graph_objects as go
    t, e, C = _online_errors(rf)
    ok = np.linalg.det(C) > 0
    nees = np.full(len(t), np.nan)
    nees[ok] = np.einsum("ni,nij,nj->n", e[ok], np.linalg.inv(C[ok]), e[ok])
    lo, hi = chi2.ppf(0.025, 3), chi2.ppf(0.975, 3)
    fig = go.Figure()
    fig.add_trace(go.Scatter(x=[t[0], t[-1], t[-1], t[0]], y=[lo, lo, hi, hi], fill="toself", mode="lines",
                             fillcolor="rgba(44,160,44,0.15)", line=dict(width=0),
                             name=f"95 % of χ²(3): [{lo:.2f}, {hi:.2f}]", hoverinfo="skip"))
    fig.add_trace(go.Scatter(x=t, y=nees, name="NEES per update", mode="lines",
                             line=dict(color=ONLINE, width=1)))
    run = np.convolve(np.nan_to_num(nees), np.ones(30) / 30, mode="same") if len(t) >= 30 else nees
    fig.add_trace(go.Scatter(x=t, y=run, name="30-update mean", mode="lines",
                             line=dict(color="#000000", width=2, dash="dot")))
    # reference lines as named traces: the legend labels them (add_hline's annotation lands off a log axis)
    fig.add_trace(_level(t, 3.0, "3: a consistent estimate", dict(color="#2ca02c", dash="dash")))
    _layout(fig, "NEES of the online position (3 is ideal)")
    fig.update_yaxes(type="log", title="NEES (squared error / covariance, 3 dof)")
    fig.update_xaxes(title="time (s)")
    return fig


def _level(t, y: float, name: str, line: dict):
    """A horizontal reference line over the time span, named in the legend."""
    import plotly.graph_objects as go
    return go.Scatter(x=[t[0], t[-1]] if len(t) else [], y=[y, y], name=name, mode="lines", line=line,
                      hoverinfo="name")


def fig_sensors(rec: dict):
    """Shares of each sensor's readings (a 100 Hz IMU and a 1 Hz GPS side by
    side), the counts on hover."""
    import plotly.graph_objects as go
    per = rec["per_sensor"]
    ids = sorted(per, key=lambda s: -per[s]["received"])
    reasons = sorted({r for s in ids for r in per[s]["rejected"]})
    n = {s: max(per[s]["received"], 1) for s in ids}
    fig = go.Figure()
    parts = [("accepted", {s: per[s]["received"] - sum(per[s]["rejected"].values()) for s in ids}, "#2ca02c")]
    parts += [(f"rejected: {r}", {s: per[s]["rejected"].get(r, 0) for s in ids}, None) for r in reasons]
    for name, counts, colour in parts:
        fig.add_trace(go.Bar(y=ids, x=[100 * counts[s] / n[s] for s in ids], name=name, orientation="h",
                             marker_color=colour, customdata=[counts[s] for s in ids],
                             hovertemplate="%{y}: %{customdata} readings (%{x:.1f} %)<extra>" + name + "</extra>"))
    fig.update_layout(barmode="stack")
    fig.update_xaxes(title="share of the sensor's readings (%)", range=[0, 100])
    fig.update_yaxes(title="sensor")
    return _layout(fig, "Readings per sensor: accepted and rejected (by reason)", 160 + 40 * len(ids))


def fig_latency(rec: dict):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots
    u = rec["updates"]
    t, cpu, wall = np.array(u["t_update"]), np.array(u["cpu_ms"]), np.array(u["wall_ms"])
    # wall time first, as the console prints it (`run`, `demo`); the main thread's CPU beside it
    fig = make_subplots(rows=1, cols=2, column_widths=[0.7, 0.3], subplot_titles=[
        "per update (red dotted: a selection applied)", "distribution of the wall time"])
    fig.add_trace(go.Scatter(x=t, y=wall, name="wall time", mode="lines", line=dict(color=SMOOTHED, width=1.2)),
                  1, 1)
    fig.add_trace(go.Scatter(x=t, y=cpu, name="CPU time (main thread)", mode="lines",
                             line=dict(color="#7f7f7f", width=1, dash="dot")), 1, 1)
    fig.add_trace(go.Histogram(x=wall, name="wall time", marker_color=SMOOTHED, showlegend=False, nbinsx=40), 1, 2)
    if len(wall):
        for q, dash in ((50, "dash"), (99, "dashdot")):
            v = float(np.percentile(wall, q))
            fig.add_trace(_level(t, v, f"wall p{q}: {v:.1f} ms", dict(color="#000000", dash=dash, width=1)), 1, 1)
    for sel in rec.get("selections", []):   # a re-selection's result applies from here
        fig.add_vline(x=sel["applied_t"] if sel.get("applied_t") is not None else sel["t"], row=1, col=1,
                      line=dict(color="#d62728", width=1, dash="dot"), annotation_text="selection",
                      annotation_font_color="#d62728")
    fig.update_xaxes(title="arrival time (s)", row=1, col=1)
    fig.update_yaxes(title="ms per update", row=1, col=1)
    fig.update_yaxes(title="updates", row=1, col=2)
    both = np.r_[cpu, wall]
    both = both[both > 0]
    if len(both):   # a log axis over the data only (an idle update would stretch it to zero)
        fig.update_yaxes(type="log", range=[np.log10(both.min()) - 0.1, np.log10(both.max()) + 0.1], row=1, col=1)
    fig.update_xaxes(title="wall time per update (ms)", row=1, col=2)
    return _layout(fig, "Update latency (wall time, as the console reports it)")


def fig_tree(sel: dict):
    """The ternary tree (paper Fig. 4): one row per level, an edge from each
    node to each parent it was made from, colour = observability index."""
    import plotly.graph_objects as go
    tree = sel["tree"]
    pos = {}
    for li, lv in enumerate(tree["levels"]):
        for ni, n in enumerate(lv):
            pos[frozenset(n["sensors"])] = ((ni - (len(lv) - 1) / 2), -(li + 1))
    ex, ey = [], []
    for lv in tree["levels"]:
        for n in lv:
            x, y = pos[frozenset(n["sensors"])]
            for par in n["parents"]:
                if frozenset(par) in pos:
                    px, py = pos[frozenset(par)]
                    ex += [px, x, None]
                    ey += [py, y, None]
    fig = go.Figure()
    fig.add_trace(go.Scatter(x=ex, y=ey, mode="lines", line=dict(color="#bbbbbb", width=1.5),
                             hoverinfo="skip", showlegend=False))
    nodes = [n for lv in tree["levels"] for n in lv]

    def group(name, pick, **marker):
        ns = [n for n in nodes if pick(n)]
        if not ns:
            return
        if marker.get("color") == "index":   # coloured by the observability index
            marker["color"] = [n["index"] for n in ns]
        fig.add_trace(go.Scatter(
            x=[pos[frozenset(n["sensors"])][0] for n in ns], y=[pos[frozenset(n["sensors"])][1] for n in ns],
            mode="markers+text", name=name, text=[_added(n) for n in ns], textposition="top center",
            hovertext=[_hover(n) for n in ns], hoverinfo="text", marker=marker))
    idx = [n["index"] for n in nodes if n["index"] is not None]
    cmin, cmax = (min(idx), max(idx)) if idx else (0, 1)
    group("within budget", lambda n: n["within_budget"] and not n["chosen"] and n["index"] is not None,
          size=16, color="index", cmin=cmin, cmax=cmax, colorscale="Viridis",
          colorbar=dict(title="observability index", exponentformat="e"),   # no SI prefix: "46.7m" read as metres
          line=dict(color="#000", width=1))
    group("not judged (a superset fits) or failed", lambda n: n["within_budget"] and not n["chosen"] and n["index"] is None,
          size=14, color="#ffffff", line=dict(color="#000", width=1))
    group("over budget", lambda n: not n["within_budget"] and not n["chosen"], size=12, symbol="x",
          color="#aaaaaa")
    group("chosen", lambda n: n["chosen"], size=24, symbol="star", color="#d62728",
          line=dict(color="#000", width=1))
    fig.update_xaxes(visible=False)
    fig.update_yaxes(title="level (sensors in the set)", tickvals=[-(i + 1) for i in range(len(tree["levels"]))],
                     ticktext=[str(i + 1) for i in range(len(tree["levels"]))])
    return _layout(fig, f"Selection at {sel['t']:.0f} s ({', '.join(sel['trigger']) or 'start'}): "
                   f"chosen {{{', '.join(sel['chosen'])}}}", 140 + 90 * len(tree["levels"]))


def _added(n: dict) -> str:
    """A node's label: the sensor it added to its first parent (the whole set at level 1)."""
    if not n["parents"]:
        return ", ".join(n["sensors"])
    return "+" + ", ".join(s for s in n["sensors"] if s not in n["parents"][0])


def _hover(n: dict) -> str:
    f = lambda x, fmt: "-" if x is None else format(x, fmt)  # noqa: E731
    return (f"{{{', '.join(n['sensors'])}}}<br>index {f(n['index'], '.4g')}<br>drift "
            f"{f(n['drift_mps'], '.4f')} m/s<br>power {n['power_w']:g} W, compute {n['compute']:g}"
            + ("" if n["within_budget"] else "<br>over budget") + (f"<br>{n['error']}" if n["error"] else ""))


# ---------------------------------------------------------------- page
_CSS = """body{font-family:system-ui,sans-serif;margin:24px auto;max-width:1200px;color:#222}
h1{font-size:1.6em}h2{font-size:1.2em;margin-top:2em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ddd;padding:3px 8px;text-align:right}
th{background:#f4f4f4}td:first-child,th:first-child{text-align:left}.note{color:#666}
pre{background:#f7f7f7;padding:8px;white-space:pre-wrap}
.health{background:#fdecea;border:2px solid #d62728;color:#8b1a1a;padding:10px 14px;font-weight:600}"""


def _table(header: list[str] | None, rows: list[list]) -> str:
    """An HTML table; header None: rows of name and value, with no header row."""
    h = "" if header is None else "<tr>" + "".join(f"<th>{html.escape(str(c))}</th>" for c in header) + "</tr>"
    b = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table>{h}{b}</table>"


def _accuracy(rf: RunFiles) -> str:
    rows = []
    st = error_stats(rf.t, rf.p, rf.truth, None, rf.C)
    sets = [("online", st)]
    if rf.smoothed is not None:
        sets.append(("smoothed", error_stats(rf.smoothed[0], rf.smoothed[1], rf.truth)))
    for name, s in sets:
        cover = "-" if s.coverage_3sigma is None else " / ".join(f"{100 * c:.1f}" for c in s.coverage_3sigma)
        rows.append([name, s.n, f"{s.rms_m:.3f}", f"{s.horizontal_rms_m:.3f}", f"{s.vertical_rms_m:.3f}",
                     f"{s.median_m:.3f}", f"{s.p90_m:.3f}", f"{s.max_m:.3f}", cover,
                     "-" if s.nees_mean is None else f"{s.nees_mean:.2f}"])
    return _table(["solution", "n", "RMS m", "horizontal m", "vertical m", "median m", "p90 m", "max m",
                   "3σ cover E/N/U %", "NEES"], rows)


def _facts(rf: RunFiles) -> str:
    rec = rf.record or {}
    rows = [["updates", len(rf.t)], ["time span (s)", f"{rf.t[0]:.1f} to {rf.t[-1]:.1f}" if len(rf.t) else "-"]]
    for k, name in (("n_readings", "readings"), ("wall_s", "run time, wall (s)"),
                    ("real_time_factor", "real-time factor"), ("smoother", "smoother"), ("rig_file", "rig"),
                    ("log_file", "log"), ("scenario", "scenario"), ("allsource", "allsource")):
        if rec.get(k) is not None:
            v = rec[k]
            rows.append([name, f"{v:.1f}" if isinstance(v, float) else v])
    if rf.truth is not None:
        rows += [["consistency", w] for w in consistency_warnings(error_stats(rf.t, rf.p, rf.truth, None, rf.C))]
    h = rec.get("health")
    if h:
        rows.append(["health (integrity monitor)", h["status"] if h.get("since") is None
                     else f"{h['status']} from t = {h['since']:.1f} s"])
    if rec.get("updates", {}).get("wall_ms"):
        c = np.array(rec["updates"]["wall_ms"])
        rows.append(["update wall time p50 / p99 / max (ms)",
                     " / ".join(f"{np.percentile(c, q):.1f}" for q in (50, 99, 100))])
    return _table(None, rows)


def _title(rf: RunFiles, run_dir: Path) -> str:
    """What was run on what: the rig's name and the log (or scenario), not the folder's name."""
    rec = rf.record or {}
    what = rec.get("rig_name") or (Path(rec["rig_file"]).name if rec.get("rig_file") else None)
    on = Path(rec["log_file"]).name if rec.get("log_file") else rec.get("scenario")
    if what and on:
        return f"allsource run: {what} on {on}"
    if what or on:
        return f"allsource run: {what or on}"
    return f"allsource run in {run_dir}"


def _sensor_table(rec: dict) -> str:
    rows = []
    types = {s["id"]: (s["type"], s["rate_hz"]) for s in rec.get("sensors", [])}
    for sid, d in sorted(rec["per_sensor"].items()):
        rej = sum(d["rejected"].values())
        ty, rate = types.get(sid, ("?", None))
        rows.append([sid, ty, "-" if rate is None else f"{rate:g}", d["received"], d["received"] - rej, rej,
                     "; ".join(f"{k}: {v}" for k, v in sorted(d["rejected"].items())) or "-"])
    return _table(["sensor", "type", "rate Hz", "received", "accepted", "rejected", "reasons"], rows)


def _health_banner(rec: dict | None) -> str:
    """The integrity monitor's flag, above everything else: a flagged run is never shown as good."""
    h = (rec or {}).get("health")
    if not h or h.get("status", "ok") == "ok":
        return ""
    since = h.get("since")
    when = "" if since is None else f" from t = {since:.1f} s"
    return (f'<p class="health" data-health="{html.escape(h["status"])}">The estimate is '
            f'{html.escape(h["status"])}{when}: {html.escape(h.get("reason", ""))}. The solutions from then on '
            "are not to be trusted, whatever the figures below show.</p>")


def build_report(run_dir: str | Path, truth: str | Path | None = None, title: str | None = None,
                 plotly_src: str | None = None) -> str:
    """The report page of a run folder, as one HTML string; with `plotly_src`
    (a relative URL) it loads plotly.js from there instead of holding it (a
    batch's runs share one copy)."""
    import plotly.io as pio
    from plotly.offline import get_plotlyjs
    rf = RunFiles.load(Path(run_dir), None if truth is None else Path(truth))
    if len(rf.t) == 0:
        raise ReportError(f"{run_dir}: solutions.csv has no updates")
    figs: list[tuple[str, str, object]] = [("trajectory", "Trajectory", fig_trajectory(rf))]
    title = title or _title(rf, Path(run_dir))
    parts = [f"<h1>{html.escape(title)}</h1>",
             _health_banner(rf.record), _facts(rf)]
    notes = []
    if rf.truth is not None:
        parts += ["<h2>Accuracy</h2>", _accuracy(rf)]
        figs += [("error", "Error and 3-sigma bounds", fig_error(rf)), ("nees", "NEES", fig_nees(rf))]
    else:
        notes.append("no ground truth (give --truth TRUTH.tum, or put truth.tum in the run folder): "
                     "no error, bound or NEES figures")
    rec = rf.record
    if rec is not None:
        figs += [("sensors", "Sensors", fig_sensors(rec)), ("latency", "Update latency", fig_latency(rec))]
        for i, sel in enumerate(s for s in rec["selections"] if s.get("tree")):
            figs.append((f"tree{i}", "Selection" if i == 0 else "", fig_tree(sel)))
        if not rec["selections"]:
            notes.append("not a selection run (allsource run --select): no ternary tree")
    else:
        notes.append("no run.json: no sensor or latency figures")
    body = []
    for key, heading, fig in figs:
        if heading:
            body.append(f"<h2>{heading}</h2>")
        if key == "sensors":
            body.append(_sensor_table(rec))
        if key.startswith("tree"):
            sel = [s for s in rec["selections"] if s.get("tree")][int(key[4:])]
            body.append(f"<pre>{html.escape(sel['tree']['summary'])}</pre>")
        body.append(f'<div data-report-figure="{key}">' + pio.to_html(
            fig, full_html=False, include_plotlyjs=False, div_id=f"fig-{key}",
            config={"displaylogo": False, "responsive": True}) + "</div>")
    note_html = "".join(f'<p class="note">{html.escape(n)}</p>' for n in notes)
    figure_list = json.dumps([k for k, _, _ in figs])
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>"
            f"{html.escape(title)}</title><style>{_CSS}</style>"
            + (f"<script>{get_plotlyjs()}</script>" if plotly_src is None
               else f"<script src='{html.escape(plotly_src)}'></script>")
            + f"</head><body data-figures='{figure_list}'>"
            + "".join(parts) + note_html + "".join(body) + "</body></html>")


def write_report(run_dir: str | Path, out: str | Path | None = None, truth=None, title=None,
                 plotly_src: str | None = None) -> Path:
    out = Path(out) if out is not None else Path(run_dir) / "report.html"
    out.write_text(build_report(run_dir, truth, title, plotly_src), encoding="utf-8")
    return out


__all__ = ["ReportError", "build_report", "write_report"]
