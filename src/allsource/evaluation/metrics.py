"""Accuracy and consistency metrics (pure algorithms, no I/O).

The paper reports 3D position RMS, median and 90th-percentile error; we add
orientation error, per-axis 3-sigma coverage (fraction of time the error lies
inside the estimated 3-sigma bound) and NEES with its chi-square interval.
`consistency_warnings` names an estimate whose bounds are too tight.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from scipy.stats import chi2


@dataclass
class Reference:
    """A ground-truth trajectory, interpolated at any time inside it."""
    t: np.ndarray
    p: np.ndarray
    R: np.ndarray | None = None   # None: position-only truth (no orientation figures)

    def __post_init__(self):
        self._slerp = None if self.R is None else Slerp(self.t, Rotation.from_matrix(self.R))

    def position(self, ts) -> np.ndarray:
        ts = np.asarray(ts)
        return np.column_stack([np.interp(ts, self.t, self.p[:, i]) for i in range(3)])

    def rotation(self, ts) -> np.ndarray:
        if self._slerp is None:
            raise ValueError("the reference has no orientation (position-only truth)")
        return self._slerp(np.clip(ts, self.t[0], self.t[-1])).as_matrix()

    @staticmethod
    def from_truth(truth) -> "Reference":
        return Reference(truth.t, truth.p, truth.R)


@dataclass
class ErrorStats:
    n: int
    rms_m: float
    median_m: float
    p90_m: float
    max_m: float
    rot_rms_deg: float | None = None
    coverage_3sigma: tuple[float, float, float] | None = None  # east, north, up
    nees_mean: float | None = None
    nees_bounds: tuple[float, float] | None = None  # 95 % interval of the mean
    horizontal_rms_m: float | None = None
    vertical_rms_m: float | None = None
    nees_axes: tuple[float, float, float] | None = None   # mean e_i^2 / sigma_i^2 (1 is ideal)

    def as_dict(self) -> dict:
        return asdict(self)


def position_errors(t, p, ref: Reference) -> np.ndarray:
    return np.asarray(p) - ref.position(t)


def error_stats(t, p, ref: Reference, R=None, cov=None) -> ErrorStats:
    """Errors of positions p (N,3) at times t against the reference; R (N,3,3)
    adds orientation error, cov (N,3,3) adds coverage and NEES."""
    t = np.asarray(t)
    inside = (t >= ref.t[0]) & (t <= ref.t[-1])
    t, p = t[inside], np.asarray(p)[inside]
    e = position_errors(t, p, ref)
    d = np.linalg.norm(e, axis=1)
    st = ErrorStats(len(d), float(np.sqrt(np.mean(d ** 2))), float(np.median(d)),
                    float(np.percentile(d, 90)), float(d.max()))
    st.horizontal_rms_m = float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))
    st.vertical_rms_m = float(np.sqrt(np.mean(e[:, 2] ** 2)))
    if R is not None and ref.R is not None:
        Rr = ref.rotation(t)
        dR = np.einsum("nji,njk->nik", Rr, np.asarray(R)[inside])
        ang = np.degrees(np.linalg.norm(Rotation.from_matrix(dR).as_rotvec(), axis=1))
        st.rot_rms_deg = float(np.sqrt(np.mean(ang ** 2)))
    if cov is not None:
        C = np.asarray(cov)[inside]
        sig = np.sqrt(np.einsum("nii->ni", C))
        st.coverage_3sigma = tuple(float(x) for x in np.mean(np.abs(e) <= 3 * sig, axis=0))
        st.nees_axes = tuple(float(x) for x in np.mean((e / sig) ** 2, axis=0))
        nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e)
        st.nees_mean = float(nees.mean())
        n = len(nees)
        st.nees_bounds = (float(chi2.ppf(0.025, 3 * n) / n), float(chi2.ppf(0.975, 3 * n) / n))
    return st


EXPECTED_COVERAGE = 0.9973   # a Gaussian error lies inside 3 sigma this often
COVERAGE_FLOOR = 0.95 * EXPECTED_COVERAGE   # below it on an axis: the bound is too tight
NEES_CEILING = 6.0   # twice the 3 of a consistent position: the covariance at most half the squared error


def consistency_warnings(st: ErrorStats) -> list[str]:
    """The signs of an overconfident estimate: an axis's 3-sigma coverage below
    95 % of the expected 99.7 %, or the mean NEES above twice its 3 degrees of
    freedom. Not the mean's chi-square interval: the errors of successive
    updates are correlated, and that interval assumes them independent (the
    demo's 400 updates give 3.56 against its 3.24). Empty without a covariance
    or when neither sign shows."""
    out = []
    if st.coverage_3sigma is not None:
        low = [f"{axis} {100 * c:.1f} %" for axis, c in zip("ENU", st.coverage_3sigma) if c < COVERAGE_FLOOR]
        if low:
            out.append(f"overconfident: 3-sigma coverage {', '.join(low)}, below {100 * COVERAGE_FLOOR:.1f} % "
                       f"(95 % of the expected {100 * EXPECTED_COVERAGE:.1f} %)")
    if st.nees_mean is not None and st.nees_mean > NEES_CEILING:
        out.append(f"overconfident: mean NEES {st.nees_mean:.2f}, above {NEES_CEILING:g} "
                   "(twice the 3 of a consistent estimate)")
    return out
