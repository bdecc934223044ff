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


_SOL_HEADER = "t t_update x y z qx qy qz qw vx vy vz c_xx c_xy c_xz c_yx c_yy c_yz c_zx c_zy c_zz"


def write_solutions(path: str | Path, solutions) -> Path:
    """Per-update solutions: time, pose, velocity and the 3x3 nav-frame position covariance."""
    path = Path(path)
    rows = []
    for s in solutions:
        q = Rotation.from_matrix(s.pose.rotation().matrix()).as_quat()
        rows.append(np.r_[s.t, s.t_update, s.pose.translation(), q, s.velocity, s.position_cov.reshape(-1)])
    np.savetxt(path, np.array(rows).reshape(-1, 21), fmt="%.9g", header=_SOL_HEADER)
    return path


def read_solutions(path: str | Path):
    """Returns (t, p, R, cov) arrays."""
    d = np.loadtxt(path, comments="#", ndmin=2)
    if d.shape[1] != 21:
        raise ValueError(f"{path}: solution lines have 21 columns ({_SOL_HEADER}), found {d.shape[1]}")
    return d[:, 0], d[:, 2:5], Rotation.from_quat(d[:, 5:9]).as_matrix(), d[:, 12:21].reshape(-1, 3, 3)
