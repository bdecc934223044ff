"""libRSF's M3500 ranging set (TU Chemnitz, CC BY-SA 4.0): a 2D robot over
3500 s with planar twist odometry (`odom2`: vx, vy, turn rate and their
variances, once a second) and ranges to known anchors (`range2`: range, its
variance, anchor x, y, id) with non-Gaussian errors: heavy-tailed,
multimodal or skewed, one input file each. Ground truth `point2`: t, x, y.

The odometry step is in the earlier pose's frame (dx = vx dt, dy = vy dt,
dyaw = wz dt): the planar odometer's `integration: earlier_frame`. Each
reading keeps its own variance (a scalar covariance for a range). The robot
starts at the truth's first point, heading along its first step."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np

from ..measurement import Measurement
from ..rig import parse_rig
from .base import Dataset, GroundTruth
from .paths import require, shared_data_dir

KINDS = ("heavy-tailed", "multimodal", "skewed")


def read_m3500(kind: str, folder: Path):
    """(odometry rows [t, vx, vy, wz, var_vx, var_vy, var_wz], range rows
    [t, range, var, ax, ay, id], truth rows [t, x, y])."""
    if kind not in KINDS:
        raise ValueError(f"M3500: unknown kind {kind!r} (known: {', '.join(KINDS)})")
    odo, rng, gt = [], [], []
    for line in require(folder / f"M3500_{kind}_Input.txt", "M3500 input").read_text().splitlines():
        f = line.split()
        if not f:
            continue
        if f[0] == "odom2":
            odo.append([float(x) for x in f[1:8]])
        elif f[0] == "range2":
            rng.append([float(x) for x in f[1:7]])
    for line in require(folder / "M3500_GT.txt", "M3500 ground truth").read_text().splitlines():
        f = line.split()
        if f and f[0] == "point2":
            gt.append([float(x) for x in f[1:4]])
    return np.array(odo), np.array(rng), np.array(gt)


def load_m3500(kind: Literal["heavy-tailed", "multimodal", "skewed"] = "heavy-tailed",
               folder: str | Path | None = None, robust: str | None = None,
               duration_s: float | None = None) -> Dataset:
    """`robust` names a robust loss for the ranges (e.g. "cauchy", "dcs")."""
    folder = Path(folder) if folder is not None else shared_data_dir() / "librsf_ranging_m3500"
    odo, rng, gt = read_m3500(kind, folder)
    t0 = float(gt[0, 0])
    t1 = float(gt[-1, 0]) if duration_s is None else t0 + duration_s
    odo = odo[(odo[:, 0] > t0) & (odo[:, 0] <= t1)]
    rng = rng[(rng[:, 0] > t0) & (rng[:, 0] <= t1)]
    ms = [Measurement.make("odometry", r[0], r[1:4], covariance=r[4:7]) for r in odo]
    ms += [Measurement.make("ranges", r[0], [r[1], r[3], r[4], 0.0], covariance=[r[2]]) for r in rng]
    ms.sort(key=lambda m: (m.t_arrival, m.sensor_id))
    # the heading at the start: the first truth step, less the first odometry's own direction
    d = gt[1, 1:3] - gt[0, 1:3]
    yaw0 = math.atan2(d[1], d[0]) - math.atan2(odo[0, 2], odo[0, 1])
    rob = {"kind": robust, "threshold": 1.345 if robust == "huber" else 2.385} if robust else None
    rig = parse_rig({
        "name": f"m3500_{kind}",
        "estimator": {"output_rate_hz": 1.0, "state_interval_s": 1.0, "max_delay_s": 30.0,
                      "cv_accel_sigma": 1.0, "cv_rot_sigma_deg": 90.0},
        "initial": {"t": t0, "position": [float(gt[0, 1]), float(gt[0, 2]), 0.0],
                    "rpy_deg": [0.0, 0.0, math.degrees(yaw0)], "position_sigma_m": 0.01,
                    "rotation_sigma_deg": 0.5, "velocity_sigma_mps": 2.0},
        "sensors": [
            # libRSF's pose graph: a state at every odometry pose (the ranges' times)
            {"id": "odometry", "type": "planar_odometer", "rate_hz": 1.0, "attach": "own_state",
             "params": {"integration": "earlier_frame"}},
            {"id": "ranges", "type": "ranging", "rate_hz": len(rng) / max(t1 - t0, 1e-9),
             "noise": {"sigma_m": 1.0}, "robust": rob},
        ]}, f"m3500_{kind}")
    keep = (gt[:, 0] >= t0) & (gt[:, 0] <= t1)
    truth = GroundTruth(gt[keep, 0], np.column_stack([gt[keep, 1:3], np.zeros(keep.sum())]),
                        np.tile(np.eye(3), (int(keep.sum()), 1, 1)),
                        frame="robot position in the anchors' frame (no orientation)", same_frame=True)
    return Dataset(f"m3500_{kind}", rig, ms, truth, notes=[
        "odometry: planar twist, integrated in the earlier pose's frame",
        "ranges: each with its own variance; no mixture model yet (issue 18)"])
