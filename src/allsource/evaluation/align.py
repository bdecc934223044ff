"""Trajectory evaluation the way evo does it (pure algorithms, no I/O).

1. associate the estimate with the reference by timestamp (nearest stamp
   within `max_diff`);
2. align: when the two trajectories live in different frames (KITTI cam0,
   a Vicon room, ECEF camera poses), find the rigid motion (SE(3), no scale)
   that best maps the estimate onto the reference, by Umeyama's closed form;
   when they share a frame, do not align; the result says which was used;
3. absolute trajectory error (ATE) on positions: RMS, median, 90th
   percentile; relative error per travelled distance (evo's RPE with a delta
   in metres).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

AlignKind = Literal["none", "se3", "sim3", "posyaw"]


class EvaluationError(ValueError):
    """Trajectories that cannot be compared (no overlap, too few pairs...)."""


def associate(t_est, t_ref, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i_est, i_ref): each estimate stamp with the nearest reference
    stamp, kept when they are at most max_diff apart. Each reference stamp is
    used once at most (the closest estimate wins), as in evo."""
    t_est = np.asarray(t_est, float)
    t_ref = np.asarray(t_ref, float)
    if t_est.size == 0 or t_ref.size == 0:
        return np.empty(0, int), np.empty(0, int)
    order = np.argsort(t_ref, kind="stable")
    ts = t_ref[order]
    k = np.clip(np.searchsorted(ts, t_est), 1, len(ts) - 1) if len(ts) > 1 else np.zeros(len(t_est), int)
    if len(ts) > 1:
        left_closer = np.abs(t_est - ts[k - 1]) <= np.abs(ts[k] - t_est)
        k = np.where(left_closer, k - 1, k)
    d = np.abs(ts[k] - t_est)
    ok = d <= max_diff
    i_est = np.nonzero(ok)[0]
    i_ref = order[k[ok]]
    # one estimate per reference stamp: keep the closest
    best: dict[int, int] = {}
    for ie, ir in zip(i_est, i_ref):
        j = best.get(ir)
        if j is None or abs(t_est[ie] - t_ref[ir]) < abs(t_est[j] - t_ref[ir]):
            best[ir] = ie
    pairs = sorted((ie, ir) for ir, ie in best.items())
    if not pairs:
        return np.empty(0, int), np.empty(0, int)
    a = np.array(pairs, int)
    return a[:, 0], a[:, 1]


@dataclass(frozen=True)
class Alignment:
    """x_ref ~= scale * R @ x_est + t."""
    kind: AlignKind
    R: np.ndarray
    t: np.ndarray
    scale: float = 1.0

    def apply(self, p) -> np.ndarray:
        return self.scale * np.asarray(p, float) @ self.R.T + self.t

    def apply_rotations(self, R_est) -> np.ndarray:
        return np.einsum("ij,njk->nik", self.R, np.asarray(R_est, float))

    def describe(self) -> str:
        if self.kind == "none":
            return "none (estimate and reference in the same frame)"
        s = f", scale {self.scale:.4f}" if self.kind == "sim3" else ""
        if self.kind == "posyaw":
            return (f"position + yaw (rotation {np.degrees(_angle(self.R)):.2f} deg about the vertical, "
                    f"translation {np.linalg.norm(self.t):.2f} m)")
        return (f"{self.kind.upper()} Umeyama (rotation {np.degrees(_angle(self.R)):.2f} deg, "
                f"translation {np.linalg.norm(self.t):.2f} m{s})")

    @staticmethod
    def identity() -> "Alignment":
        return Alignment("none", np.eye(3), np.zeros(3))


def _angle(R) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def umeyama(src, dst, with_scale: bool = False) -> Alignment:
    """Least-squares similarity (or rigid motion) mapping src onto dst
    (Umeyama 1991): minimises sum |dst_i - (s R src_i + t)|^2."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise EvaluationError(f"umeyama needs two (N,3) arrays, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise EvaluationError(f"umeyama needs at least 3 point pairs, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    scale = 1.0
    if with_scale:
        var_s = np.mean(np.sum(xs ** 2, axis=1))
        if var_s <= 0:
            raise EvaluationError("umeyama: source points are all equal")
        scale = float(np.trace(np.diag(D) @ S) / var_s)
    t = mu_d - scale * R @ mu_s
    return Alignment("sim3" if with_scale else "se3", R, t, scale)


def posyaw(src, dst) -> Alignment:
    """Least-squares translation and rotation about the vertical (the 4 degrees
    of freedom a visual-inertial or IMU-aided estimate cannot observe, with
    gravity fixing roll and pitch): a 2D Procrustes on x, y and the mean z."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    if src.shape != dst.shape or len(src) < 2:
        raise EvaluationError(f"posyaw needs two (N,3) arrays of 2 or more points, got {src.shape}, {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src[:, :2] - mu_s[:2], dst[:, :2] - mu_d[:2]
    c = float(np.sum(xs[:, 0] * xd[:, 0] + xs[:, 1] * xd[:, 1]))
    d = float(np.sum(xs[:, 0] * xd[:, 1] - xs[:, 1] * xd[:, 0]))
    yaw = math.atan2(d, c)
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return Alignment("posyaw", R, mu_d - R @ mu_s)


@dataclass
class AteResult:
    n: int
    rms_m: float
    mean_m: float
    median_m: float
    p90_m: float
    max_m: float
    alignment: str           # human-readable: which alignment was used
    align_kind: AlignKind
    max_diff_s: float

    def as_dict(self) -> dict:
        return asdict(self)


def _stats(d: np.ndarray) -> tuple[float, float, float, float, float]:
    return (float(np.sqrt(np.mean(d ** 2))), float(np.mean(d)), float(np.median(d)),
            float(np.percentile(d, 90)), float(np.max(d)))


def ate(t_est, p_est, t_ref, p_ref, align: AlignKind = "se3", max_diff: float = 0.01,
        min_pairs: int = 3) -> tuple[AteResult, Alignment, tuple[np.ndarray, np.ndarray]]:
    """Absolute trajectory error on positions after association and the
    requested alignment. Returns (result, alignment, (i_est, i_ref))."""
    p_est = np.asarray(p_est, float)
    p_ref = np.asarray(p_ref, float)
    ie, ir = associate(t_est, t_ref, max_diff)
    if len(ie) < min_pairs:
        raise EvaluationError(f"only {len(ie)} timestamp pairs within {max_diff} s "
                              f"(estimate {_span(t_est)}, reference {_span(t_ref)})")
    a, b = p_est[ie], p_ref[ir]
    if align == "none":
        al = Alignment.identity()
    elif align in ("se3", "sim3"):
        al = umeyama(a, b, with_scale=(align == "sim3"))
    elif align == "posyaw":
        al = posyaw(a, b)
    else:
        raise EvaluationError(f"unknown alignment {align!r} (none, se3, sim3, posyaw)")
    d = np.linalg.norm(al.apply(a) - b, axis=1)
    rms, mean, med, p90, mx = _stats(d)
    return AteResult(len(d), rms, mean, med, p90, mx, al.describe(), al.kind, max_diff), al, (ie, ir)


def _span(t) -> str:
    t = np.asarray(t, float)
    return "empty" if t.size == 0 else f"{t.min():.3f}..{t.max():.3f} s"


@dataclass
class RpeResult:
    delta_m: float
    n: int
    rms_m: float
    median_m: float
    p90_m: float
    rms_percent: float     # translation error per distance travelled, %
    rot_rms_deg: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def path_pairs(p_ref, delta_m: float) -> list[tuple[int, int]]:
    """Consecutive, non-overlapping index pairs (i, j) such that the reference
    path from i to j first reaches delta_m (evo's default RPE pairing)."""
    p = np.asarray(p_ref, float)
    if len(p) < 2 or delta_m <= 0:
        return []
    seg = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    pairs, i = [], 0
    while True:
        j = int(np.searchsorted(seg, seg[i] + delta_m, side="left"))
        if j >= len(p):
            return pairs
        pairs.append((i, j))
        i = j


def rpe_per_distance(p_est, p_ref, delta_m: float, R_est=None, R_ref=None) -> RpeResult:
    """Relative error over segments of `delta_m` metres of reference path.

    Arrays are already associated (row k of the estimate goes with row k of
    the reference). With orientations the error is the translation of
    (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), as evo's RPE; without, the difference of
    the displacement vectors (invariant to any common rigid motion of the
    estimate only up to its rotation, so align first when frames differ).
    """
    p_est = np.asarray(p_est, float)
    p_ref = np.asarray(p_ref, float)
    if p_est.shape != p_ref.shape:
        raise EvaluationError(f"rpe: estimate {p_est.shape} and reference {p_ref.shape} differ")
    pairs = path_pairs(p_ref, delta_m)
    if not pairs:
        raise EvaluationError(f"rpe: the reference path is shorter than delta {delta_m} m")
    errs, rots = [], []
    for i, j in pairs:
        if R_est is not None and R_ref is not None:
            Qi, Qj, Pi, Pj = R_ref[i], R_ref[j], R_est[i], R_est[j]
            dq = Qi.T @ (p_ref[j] - p_ref[i])            # reference motion in frame i
            dp = Pi.T @ (p_est[j] - p_est[i])            # estimated motion in frame i
            dRq, dRp = Qi.T @ Qj, Pi.T @ Pj
            errs.append(np.linalg.norm(dRq.T @ (dp - dq)))
            rots.append(np.degrees(_angle(dRq.T @ dRp)))
        else:
            errs.append(np.linalg.norm((p_est[j] - p_est[i]) - (p_ref[j] - p_ref[i])))
    e = np.asarray(errs)
    rms = float(np.sqrt(np.mean(e ** 2)))
    return RpeResult(delta_m, len(e), rms, float(np.median(e)), float(np.percentile(e, 90)),
                     100.0 * rms / delta_m,
                     float(np.sqrt(np.mean(np.square(rots)))) if rots else None)


def interpolate_positions(t_query, t, p, v=None) -> np.ndarray:
    """Positions of a trajectory at other times: cubic Hermite when the
    velocities are known (exact for constant acceleration), else linear.
    Times outside [t0, tN] are clamped to the ends."""
    t = np.asarray(t, float)
    p = np.asarray(p, float)
    tq = np.clip(np.asarray(t_query, float), t[0], t[-1])
    if v is None or len(t) < 2:
        return np.column_stack([np.interp(tq, t, p[:, i]) for i in range(p.shape[1])])
    v = np.asarray(v, float)
    k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    h = t[k + 1] - t[k]
    s = ((tq - t[k]) / h)[:, None]
    h = h[:, None]
    h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
    h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
    return h00 * p[k] + h10 * h * v[k] + h01 * p[k + 1] + h11 * h * v[k + 1]


def ate_interpolated(t_est, p_est, t_ref, p_ref, align: AlignKind = "se3",
                     max_gap: float = 0.5) -> tuple[AteResult, Alignment]:
    """ATE with the reference interpolated (linearly) at the estimate's times
    instead of nearest-stamp association: for a reference sampled more
    sparsely than the vehicle's motion allows (20 Hz at 30 m/s is 1.5 m per
    sample). Estimate times outside the reference or in a reference gap over
    max_gap seconds are left out."""
    t_est = np.asarray(t_est, float)
    t_ref = np.asarray(t_ref, float)
    p_ref = np.asarray(p_ref, float)
    k = np.searchsorted(t_ref, t_est)
    ok = (k > 0) & (k < len(t_ref))
    kk = np.clip(k, 1, len(t_ref) - 1)
    ok &= (t_ref[kk] - t_ref[kk - 1]) <= max_gap
    ok |= np.isin(t_est, t_ref)
    if ok.sum() < 3:
        raise EvaluationError(f"only {int(ok.sum())} estimate times inside the reference "
                              f"(estimate {_span(t_est)}, reference {_span(t_ref)})")
    ref = np.column_stack([np.interp(t_est[ok], t_ref, p_ref[:, i]) for i in range(3)])
    res, al, _ = ate(t_est[ok], np.asarray(p_est, float)[ok], t_est[ok], ref, align, max_diff=0.0)
    return res, al
