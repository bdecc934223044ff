"""Trajectory files in TUM format: `t x y z qx qy qz qw` per line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


def write_tum(path: str | Path, t, p, R) -> Path:
    path = Path(path)
    q = Rotation.from_matrix(np.asarray(R)).as_quat()  # x y z w
    data = np.column_stack([np.asarray(t), np.asarray(p), q])
    np.savetxt(path, data, fmt="%.9f", header="t x y z qx qy qz qw")
    return path


def read_tum(path: str | Path):
    """Returns (t, p (N,3), R (N,3,3))."""
    d = np.loadtxt(path, comments="#", ndmin=2)
    if d.shape[1] != 8:
        raise ValueError(f"{path}: TUM lines have 8 columns, found {d.shape[1]}")
    return d[:, 0], d[:, 1:4], Rotation.from_quat(d[:, 4:8]).as_matrix()
