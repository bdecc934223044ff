"""The batch's one HTML page (self-contained, as the run report): counts, a
sortable table of the runs with links to each run's own report, and, where
there is a truth, the accuracy against the cost per variant and the NEES."""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

from .run import PLOTLY_JS

SHOWN = [("input", "input"), ("variant", "variant"), ("status", "status"), ("rms_m", "RMS m"),
         ("nees_mean", "NEES"), ("coverage_e", "cover E"), ("coverage_n", "cover N"), ("coverage_u", "cover U"),
         ("health", "health"), ("real_time_factor", "real time x"), ("update_cpu_p50_ms", "update p50 ms"),
         ("update_cpu_p99_ms", "update p99 ms"), ("rejections", "rejected"), ("failure", "failure")]

_CSS = """body{font-family:system-ui,sans-serif;margin:24px auto;max-width:1300px;color:#222}
h1{font-size:1.6em}h2{font-size:1.2em;margin-top:2em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:8px 0;font-size:0.9em}td,th{border:1px solid #ddd;padding:3px 8px}
th{background:#f4f4f4;cursor:pointer;user-select:none}td.num{text-align:right}.note{color:#666}
tr.failed td,tr.timeout td{background:#fdecea}td.inconsistent{color:#8b1a1a;font-weight:600}"""

# click a header: sort by it (numbers as numbers, empty cells last); again: the other way
_SORT_JS = """document.querySelectorAll('table.runs th').forEach((th, col) => th.addEventListener('click', () => {
  const body = th.closest('table').tBodies[0], up = th.dataset.dir !== 'up';
  th.closest('tr').querySelectorAll('th').forEach(h => delete h.dataset.dir);
  th.dataset.dir = up ? 'up' : 'down';
  const key = tr => tr.cells[col].dataset.v;
  Array.from(body.rows).sort((a, b) => {
    const x = key(a), y = key(b);
    if (x === '' || y === '') return (x === '') - (y === '');
    const nx = Number(x), ny = Number(y);
    const c = isNaN(nx) || isNaN(ny) ? x.localeCompare(y) : nx - ny;
    return up ? c : -c;
  }).forEach(tr => body.appendChild(tr));
}));"""


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _table(rows: list[dict]) -> str:
    head = "".join(f"<th>{html.escape(name)}</th>" for _, name in SHOWN) + "<th>report</th>"
    body = []
    for r in rows:
        cells = []
        for k, _ in SHOWN:
            v = r.get(k)
            cls = "num" if isinstance(v, (int, float)) and not isinstance(v, bool) else (
                "inconsistent" if k == "health" and v not in (None, "ok") else "")
            cells.append(f'<td class="{cls}" data-v="{html.escape("" if v is None else str(v))}">'
                         f"{html.escape(_fmt(v))}</td>")
        link = f'<a href="{html.escape(r["report"])}">report</a>' if r.get("report") else ""
        cells.append(f'<td data-v="">{link}</td>')
        body.append(f'<tr class="{html.escape(r.get("status") or "")}" data-run="{r["run"]}">' + "".join(cells)
                    + "</tr>")
    return f'<table class="runs"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'


def fig_cost(rows: list[dict]):
    """Accuracy against cost, one trace per variant."""
    import plotly.graph_objects as go
    fig = go.Figure()
    for v in sorted({r["variant"] for r in rows}):
        rs = [r for r in rows if r["variant"] == v]
        fig.add_trace(go.Scatter(x=[r["update_cpu_p50_ms"] for r in rs], y=[r["rms_m"] for r in rs],
                                 mode="markers", name=v, marker=dict(size=9), text=[r["input"] for r in rs],
                                 hovertemplate="%{text}<br>update p50 %{x:.2f} ms<br>RMS %{y:.3f} m"
                                 f"<extra>{html.escape(v)}</extra>"))
    fig.update_layout(title="Accuracy against cost, per variant", height=460, template="plotly_white",
                      margin=dict(l=60, r=20, t=50, b=45), legend=dict(orientation="h", y=-0.18))
    fig.update_xaxes(title="per-update CPU, median (ms)")
    fig.update_yaxes(title="online position RMS (m)", rangemode="tozero")
    return fig


def fig_nees(rows: list[dict]):
    """Each run's mean NEES per variant (3 is ideal for the 3-dof position)."""
    import plotly.graph_objects as go
    fig = go.Figure()
    for v in sorted({r["variant"] for r in rows}):
        rs = [r for r in rows if r["variant"] == v and r.get("nees_mean") is not None]
        fig.add_trace(go.Box(y=[r["nees_mean"] for r in rs], name=v, boxpoints="all", text=[r["input"] for r in rs]))
    fig.add_hline(y=3.0, line=dict(color="#2ca02c", dash="dash"), annotation_text="3 (consistent)")
    fig.update_layout(title="Mean NEES of each run, per variant", height=420, template="plotly_white",
                      margin=dict(l=60, r=20, t=50, b=45), showlegend=False)
    vals = [r["nees_mean"] for r in rows if r.get("nees_mean")] + [3.0]
    fig.update_yaxes(title="NEES", type="log",   # the data's span (the line's label would stretch it)
                     range=[math.log10(min(vals)) - 0.2, math.log10(max(vals)) + 0.2])
    return fig


def build_summary(rows: list[dict], name: str) -> str:
    import plotly.io as pio
    from plotly.offline import get_plotlyjs
    n_ok = sum(r["status"] == "ok" for r in rows)
    n_flag = sum(r["status"] == "ok" and r.get("health") not in (None, "ok") for r in rows)
    counts = (f"{len(rows)} runs: {n_ok} finished ({n_flag} flagged inconsistent by the integrity monitor), "
              f"{sum(r['status'] == 'failed' for r in rows)} failed, "
              f"{sum(r['status'] == 'timeout' for r in rows)} over their time limit")
    judged = [r for r in rows if r["status"] == "ok" and r.get("rms_m") is not None]
    figs = [("cost", fig_cost(judged)), ("nees", fig_nees(judged))] if judged else []
    parts = [f"<h1>{html.escape(name)}</h1>", f'<p id="counts">{html.escape(counts)}</p>', "<h2>Runs</h2>",
             '<p class="note">click a column to sort by it; figures of the online solutions against the truth '
             "(where there is one); the results table is results.parquet / results.csv</p>",
             _table(rows)]
    if not judged:
        parts.append('<p class="note">no finished run has a truth: no accuracy figures</p>')
    for key, fig in figs:
        parts.append(f'<div data-summary-figure="{key}">' + pio.to_html(
            fig, full_html=False, include_plotlyjs=False, div_id=f"fig-{key}",
            config={"displaylogo": False, "responsive": True}) + "</div>")
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(name)}</title>"
            f"<style>{_CSS}</style><script>{get_plotlyjs()}</script></head>"
            f"<body data-figures='{json.dumps([k for k, _ in figs])}'>" + "".join(parts)
            + f"<script>{_SORT_JS}</script></body></html>")


def write_summary(rows: list[dict], out_dir: str | Path, name: str) -> Path:
    out = Path(out_dir)
    from plotly.offline import get_plotlyjs
    (out / PLOTLY_JS).write_text(get_plotlyjs(), encoding="utf-8")   # the runs' reports load it
    path = out / "summary.html"
    path.write_text(build_summary(rows, name), encoding="utf-8")
    return path


__all__ = ["build_summary", "write_summary"]
