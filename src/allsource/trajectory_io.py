"""Trajectory files: TUM (`t x y z qx qy qz qw` per line, read by evo), KITTI
(the 3x4 pose matrix, row-major, per line), and the per-update solutions as a
CSV with named columns (pose, velocity, covariance) and as the 21-column text
file `allsource eval` reads."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


def write_tum(path: str | Path, t, p, R) -> Path:
    """R None: a position-only file (t x y z), which read_tum and evo read too."""
    path = Path(path)
    if R is None:
        np.savetxt(path, np.column_stack([np.asarray(t), np.asarray(p)]), fmt="%.9f", header="t x y z")
        return path
    q = Rotation.from_matrix(np.asarray(R)).as_quat()  # x y z w
    data = np.column_stack([np.asarray(t), np.asarray(p), q])
    np.savetxt(path, data, fmt="%.9f", header="t x y z qx qy qz qw")
    return path


def read_tum(path: str | Path):
    """Returns (t, p (N,3), R (N,3,3)); R is None for a position-only file
    (4 columns: t x y z)."""
    d = np.loadtxt(path, comments="#", ndmin=2)
    if d.shape[1] == 4:
        return d[:, 0], d[:, 1:4], None
    if d.shape[1] != 8:
        raise ValueError(f"{path}: TUM lines have 8 columns (or 4 for positions only), found {d.shape[1]}")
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


def write_kitti(path: str | Path, p, R) -> Path:
    """KITTI odometry format: the 3x4 [R | p] of each pose, row-major, 12 numbers a line."""
    path = Path(path)
    R = np.asarray(R, float)
    p = np.asarray(p, float)
    rows = np.concatenate([R, p[:, :, None]], axis=2).reshape(len(p), 12)
    np.savetxt(path, rows, fmt="%.9e")
    return path


_NAMES9 = ["rx", "ry", "rz", "x", "y", "z", "vx", "vy", "vz"]


def write_solutions_csv(path: str | Path, solutions) -> Path:
    """Per-update solutions with named columns: t (the state's time), t_update,
    position x y z (m), quaternion qx qy qz qw, velocity vx vy vz (m/s, navigation
    frame) and the covariance's upper triangle, cov_a_b: of the position alone,
    or with estimator.solution_covariance: full, of rotation (rad, body frame),
    position and velocity; last, health (ok, or inconsistent once the integrity
    monitor flagged the run)."""
    import csv
    path = Path(path)
    sols = list(solutions)
    full = bool(sols) and all(s.covariance is not None for s in sols)
    names = _NAMES9 if full else _NAMES9[3:6]
    pairs = [(i, j) for i in range(len(names)) for j in range(i, len(names))]
    header = ["t", "t_update", "x", "y", "z", "qx", "qy", "qz", "qw", "vx", "vy", "vz"] + \
        [f"cov_{names[i]}_{names[j]}" for i, j in pairs] + ["health"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for s in sols:
            q = Rotation.from_matrix(s.pose.rotation().matrix()).as_quat()
            C = s.covariance if full else s.position_cov
            w.writerow([repr(float(x)) for x in np.r_[s.t, s.t_update, s.pose.translation(), q, s.velocity,
                                                       [C[i, j] for i, j in pairs]]] + [s.health])
    return path


def read_solutions_csv(path: str | Path):
    """solutions.csv back as arrays: (t, p (N,3), R (N,3,3), v (N,3), C (N,3,3)
    position covariance, C9 (N,9,9) or None when the file has the position block only)."""
    d = np.genfromtxt(path, delimiter=",", names=True, ndmin=1)
    cols = d.dtype.names or ()
    need = ["t", "x", "y", "z", "qx", "qy", "qz", "qw", "vx", "vy", "vz"]
    missing = [c for c in need if c not in cols]
    if missing:
        raise ValueError(f"{path}: not a solutions.csv (missing columns {', '.join(missing)})")
    col = lambda *names: np.column_stack([np.atleast_1d(d[n]) for n in names])  # noqa: E731
    t = np.atleast_1d(d["t"])
    full = "cov_rx_rx" in cols
    names = _NAMES9 if full else _NAMES9[3:6]
    C = np.zeros((len(t), len(names), len(names)))
    for i in range(len(names)):
        for j in range(i, len(names)):
            C[:, i, j] = C[:, j, i] = np.atleast_1d(d[f"cov_{names[i]}_{names[j]}"])
    R = Rotation.from_quat(col("qx", "qy", "qz", "qw")).as_matrix()
    return (t, col("x", "y", "z"), R, col("vx", "vy", "vz"), C[:, 3:6, 3:6] if full else C,
            C if full else None)


def truth_meta_path(truth_tum: str | Path) -> Path:
    return Path(truth_tum).with_suffix(".json")


def write_truth_meta(truth_tum: str | Path, frame: str, same_frame: bool) -> Path:
    """truth.json beside truth.tum: what the truth is the pose of, and whether an
    estimate of the rig is in its frame (False: evaluate with an SE(3) alignment)."""
    import json
    p = truth_meta_path(truth_tum)
    p.write_text(json.dumps({"frame": frame, "same_frame": bool(same_frame)}, indent=2) + "\n")
    return p


def read_truth_meta(truth_tum: str | Path) -> dict | None:
    import json
    p = truth_meta_path(truth_tum)
    if not p.exists():
        return None
    try:
        d = json.loads(p.read_text())
    except ValueError:
        return None
    return d if isinstance(d, dict) and isinstance(d.get("same_frame"), bool) else None
