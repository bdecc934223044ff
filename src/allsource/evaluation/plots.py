"""Plots: trajectory against ground truth, and position error with its
3-sigma bound per axis (like the paper's Fig. 5)."""

from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure
import numpy as np  # noqa: E402

from .metrics import Reference  # noqa: E402


def plot_trajectory(path, ref: Reference | None, tracks: dict[str, np.ndarray], title: str = "") -> Path:
    """Top view (east-north) of the reference (if any) and each estimated track (N,3)."""
    fig = Figure(figsize=(7, 7))
    ax = fig.subplots()
    if ref is not None:
        ax.plot(ref.p[:, 0], ref.p[:, 1], "b-", lw=2, label="ground truth")
    for (name, p), c in zip(tracks.items(), ["r", "g", "m", "c", "k"]):
        ax.plot(p[:, 0], p[:, 1], c + "-", lw=1, label=name)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)


def plot_error_bounds(path, t, err, cov, title: str = "", drift=None) -> Path:
    """Position error (blue) and +-3 sigma (red) along east, north, up.
    `drift`, if given, is (t_window_end, slope, intercept) of a fitted 3-sigma
    line, drawn in green like the paper's Fig. 5."""
    sig3 = 3 * np.sqrt(np.einsum("nii->ni", cov))
    fig = Figure(figsize=(9, 7))
    axes = fig.subplots(3, 1, sharex=True)
    for i, (ax, name) in enumerate(zip(axes, ["east", "north", "up"])):
        ax.plot(t, err[:, i], "b-", lw=1, label="error")
        ax.plot(t, sig3[:, i], "r-", lw=1, label="3 sigma")
        ax.plot(t, -sig3[:, i], "r-", lw=1)
        if drift is not None:
            tw, a, b = drift
            ax.plot(t, a * (t - t[0]) + b, "g--", lw=1, label="predicted drift")
        ax.set_ylabel(f"{name} (m)")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper left")
    axes[0].set_title(title)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)
