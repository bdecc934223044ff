"""Fig. 8 of the paper: feature measurements available and selected per
frame for one camera (top), and inference time per update with and without
the maturity-based selection (bottom)."""

from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure
import numpy as np  # noqa: E402


def plot_feature_selection(path, frames, update_times: dict[str, tuple], camera: str = "",
                           rms: dict[str, float] | None = None) -> Path:
    """frames: FrameRecords (t, available, selected) of one camera with selection on;
    update_times: label -> (t_update array, wall seconds array); rms: label -> 3D RMS (m)."""
    t = np.array([f.t for f in frames])
    fig = Figure(figsize=(9, 6.5))
    (a1, a2) = fig.subplots(2, 1, sharex=True)
    a1.plot(t, [f.available for f in frames], "b-", lw=1, label="available")
    # frames that are not keyframes (standing still) use nothing: the line joins the keyframes
    kf = [f for f in frames if getattr(f, "keyframe", True)]
    a1.plot([f.t for f in kf], [f.selected for f in kf], "r-", lw=1, label="selected (keyframes)")
    a1.set_ylabel("features per frame")
    a1.set_title(f"feature measurements, camera {camera}")
    a1.grid(True, alpha=0.3)
    a1.legend()
    for (label, (tu, w)), c in zip(update_times.items(), ["b", "r", "g", "m"]):
        extra = f" (3D RMS {rms[label]:.2f} m)" if rms and label in rms else ""
        a2.plot(tu, w, c + "-", lw=1, label=label + extra)
    a2.set_ylabel("inference time per update (s)")
    a2.set_xlabel("time (s)")
    a2.grid(True, alpha=0.3)
    a2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)
