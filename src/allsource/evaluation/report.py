"""Evaluate a run against a reference: the numbers, the table, the plots."""

from __future__ import annotations

from pathlib import Path


from .metrics import ErrorStats, Reference, error_stats, position_errors
from .plots import plot_error_bounds, plot_trajectory


def evaluate_run(result, ref: Reference) -> dict[str, ErrorStats]:
    """Online (per-update) and smoothed (all states, after the last update) errors."""
    t, p, R, C = result.online()
    ts, ps, Rs = result.smoothed()
    return {"online": error_stats(t, p, ref, R, C), "smoothed": error_stats(ts, ps, ref, Rs)}


def stats_table(stats: dict[str, ErrorStats], title: str = "accuracy"):
    from rich.table import Table
    tab = Table(title=title)
    rot_any = any(s.rot_rms_deg is not None for s in stats.values())
    cols = ["solution", "n", "RMS m", "horiz. m", "vert. m", "median m", "p90 m", "max m"] + \
        (["rot RMS °"] if rot_any else []) + ["3σ cover E/N/U", "NEES", "NEES E/N/U"]
    for col in cols:
        tab.add_column(col, justify="right")
    for name, s in stats.items():
        cov = "-" if s.coverage_3sigma is None else "/".join(f"{100 * x:.0f}" for x in s.coverage_3sigma) + " %"
        nees = "-" if s.nees_mean is None else f"{s.nees_mean:.2f}"
        axes = "-" if s.nees_axes is None else "/".join(f"{x:.2f}" for x in s.nees_axes)
        row = [name, str(s.n), f"{s.rms_m:.2f}", _f(s.horizontal_rms_m), _f(s.vertical_rms_m),
               f"{s.median_m:.2f}", f"{s.p90_m:.2f}", f"{s.max_m:.2f}"]
        if rot_any:
            row.append("-" if s.rot_rms_deg is None else f"{s.rot_rms_deg:.2f}")
        tab.add_row(*row, cov, nees, axes)
    return tab


def _f(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def write_plots(out: Path, result, ref: Reference, title: str) -> list[Path]:
    out = Path(out)
    t, p, R, C = result.online()
    _, ps, _ = result.smoothed()
    return [plot_trajectory(out / "trajectory.png", ref, {"online": p, "smoothed": ps}, title),
            plot_error_bounds(out / "position_error.png", t, position_errors(t, p, ref), C,
                              f"{title}: online position error and 3-sigma bound")]
