"""Tables and figures shared by the experiments: the ternary tree as text
(paper Fig. 6) and as a PNG, and the regret table."""

from __future__ import annotations

import math
from pathlib import Path

from allsource.selection.select import Selection


def label(sensors, short: dict | None = None) -> str:
    return "{" + ", ".join((short or {}).get(s, s) for s in sensors) + "}"


def tree_rows(sel: Selection, runs: dict | None = None) -> list[dict]:
    """One row per tree node: level, subset, index, drift, full-run stats, max-index mark."""
    marks = sel.max_index_nodes()
    rows = []
    for lv in sel.levels:
        for n in lv:
            e = sel.eval_of(n)
            r = (runs or {}).get(n.key)
            st = r.stats if r is not None else None
            rows.append({
                "level": n.level, "sensors": list(n.sensors),
                "index": e.index if e else math.nan, "drift_mps": e.drift_mps if e else math.nan,
                "eval_s": e.wall_s if e else math.nan, "error": e.error if e else None,
                "rms_m": st.rms_m if st else math.nan, "median_m": st.median_m if st else math.nan,
                "p90_m": st.p90_m if st else math.nan,
                "max_index": marks.get(n.level) == n.sensors,
                "candidate": n.sensors in sel.candidates, "chosen": n.sensors == sel.chosen})
    return rows


def format_tree(rows: list[dict], short: dict | None = None) -> str:
    w = max(len(label(r["sensors"], short)) for r in rows)
    head = (f"{'lvl':>3}  {'subset':<{w}}  {'index':>9}  {'drift m/s':>9}  "
            f"{'RMS m':>8}  {'median m':>8}  {'p90 m':>8}")
    lines = [head, "-" * len(head)]
    last = None
    for r in rows:
        if last is not None and r["level"] != last:
            lines.append("")
        last = r["level"]
        mark = "*" if r["max_index"] else " "
        lines.append(f"{r['level']:>3}{mark} {label(r['sensors'], short):<{w}}  {r['index']:>9.4g}  "
                     f"{r['drift_mps']:>9.4f}  {r['rms_m']:>8.2f}  {r['median_m']:>8.2f}  {r['p90_m']:>8.2f}"
                     + (f"  [{r['error']}]" if r["error"] else ""))
    lines.append("* = node with the largest observability index of its level (within 1 %: a tie, broken by "
                 "the lower drift rate, as the selection does)")
    return "\n".join(lines)


def draw_tree(rows: list[dict], path: str | Path, short: dict | None = None, title: str = "") -> Path:
    """Levels top to bottom, nodes left to right, the max-index node highlighted."""
    from matplotlib.figure import Figure

    path = Path(path)
    levels = sorted({r["level"] for r in rows})
    by_level = {lv: [r for r in rows if r["level"] == lv] for lv in levels}
    width = max(len(v) for v in by_level.values())
    fig = Figure(figsize=(5.2 * width, 1.45 * len(levels) + 0.8))
    ax = fig.subplots()
    pos = {}
    for lv in levels:
        nodes = by_level[lv]
        for i, r in enumerate(nodes):
            x = (i + 0.5) * width / len(nodes)
            y = -lv
            pos[frozenset(r["sensors"])] = (x, y)
    for r in rows:   # edges to every node of the level above that is a subset (merged parents)
        x, y = pos[frozenset(r["sensors"])]
        for q in by_level.get(r["level"] - 1, []):
            if set(q["sensors"]) < set(r["sensors"]):
                px, py = pos[frozenset(q["sensors"])]
                ax.plot([px, x], [py - 0.28, y + 0.28], color="0.7", lw=0.8, zorder=1)
    for r in rows:
        x, y = pos[frozenset(r["sensors"])]
        txt = (f"{label(r['sensors'], short)}\n"
               f"index {r['index']:.3g}   drift {r['drift_mps']:.3f} m/s\n"
               f"RMS {r['rms_m']:.2f}  med {r['median_m']:.2f}  p90 {r['p90_m']:.2f} m")
        face = "#ffd27f" if r["max_index"] else "white"
        edge = "#c0392b" if r["chosen"] else "0.3"
        ax.text(x, y, txt, ha="center", va="center", fontsize=7.5, zorder=2,
                bbox=dict(boxstyle="round,pad=0.35", fc=face, ec=edge, lw=2.0 if r["chosen"] else 0.8))
    ax.set_xlim(0, width)
    ax.set_ylim(-levels[-1] - 0.7, -levels[0] + 0.7)
    ax.set_yticks([-lv for lv in levels], [f"level {lv}" for lv in levels])
    ax.set_xticks([])
    for s in ("top", "right", "bottom"):
        ax.spines[s].set_visible(False)
    ax.set_title(title + ("\n" if title else "") + "highlighted: max index of the level; red frame: chosen",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def format_regret(rows: list[dict], short: dict | None = None) -> str:
    lines = [f"{'k':>2}  {'chosen (tree)':<44} {'RMS m':>8}  {'best k-subset (oracle)':<44} {'RMS m':>8}  {'regret':>6}"]
    for r in rows:
        lines.append(f"{r['k']:>2}  {label(r['chosen'], short):<44} {r['chosen_rms']:>8.2f}  "
                     f"{label(r['best'], short):<44} {r['best_rms']:>8.2f}  {r['regret']:>6.3f}")
    return "\n".join(lines)
