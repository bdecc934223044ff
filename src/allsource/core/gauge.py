"""The window's gauge, and marginals that keep their answer to it.

A rig of an IMU and relative sensors (cameras, scan matching) observes
neither where the map is nor which way it faces: a translation of every
variable together and a rotation of all of them about the up axis (the
gauge) change no such factor's error. What the window knows along the gauge
came from a few readings (the first state's prior, a compass, a fix) and
sits in the fixed-lag marginal, a linear factor made at the linearization
point of its variables.

A refreshed window (`FixedLagBackend.refresh`) relinearizes those variables
while the marginal keeps its Jacobian. At the new point the gauge's
directions in the variables' tangents are not those the Jacobian was made
at, so the marginal gains information along them that no reading gave:
Scenario 1 seed 21, IMU + three cameras + 2D lidar (no heading sensor),
reported a heading sigma of 0.15 deg where its only heading information,
the first state's prior, gives 1 deg, and left the truth by 30 m in 120 s
(docs/cameras.md, "Under the fixed-lag backend").

`AnchoredMarginal` reads such a factor at another point so that it answers a
rotation of the whole map about the up axis through the navigation frame's
origin as it did where it was made, and every direction orthogonal to that
with the error's own derivative (the observability-constrained Jacobian of
OC-VINS, Hesch et al. 2014). That rotation's direction in a variable's
tangent carries the variable's position (a lever arm of tens to hundreds of
metres), so it is where a fixed Jacobian goes most wrong. Anchoring the three
translations as well is more accurate but leaves the window's position held
by the first prior alone, which the `cameras` scenario's Cholesky then found
indeterminate (QR took over, at twice the cost); so did anchoring the heading
apart from the translations
(benchmarks/results/2026-12-21-gauge-anchored-marginal.md).

The anchored factor is the marginal's Hessian changed by a low-rank term,
never a Jacobian: the marginal of a camera window spans hundreds of
landmarks (up to 750 columns), and GTSAM eliminates a dense Jacobian that
size ten times slower than the same Hessian (240 against 24 ms) and takes
150 ms to turn the Hessian into one. A refresh reads it at the window's new
point (`AnchoredMarginal.at`), and each update while the window holds it
reads it again where that update linearizes its variables
(`FixedLagBackend.update`), as a nonlinear factor would be: the first
usually marginalizes it away with its state.
"""

from __future__ import annotations

from typing import Callable

import gtsam
import numpy as np

UP = np.array([0.0, 0.0, 1.0])   # the navigation frame's up axis (the IMU's gravity is -UP)
# a variable's kind says how the gauge moves it: a Pose3 (tangent [rotation, translation] in its
# body frame), a velocity or a point in the navigation frame, or not at all (a bias)
KINDS = ("pose", "velocity", "point", "invariant")
_READ = {"pose": "atPose3", "velocity": "atVector", "point": "atPoint3"}


def directions(kind: str, value) -> np.ndarray:
    """The gauge's 4 directions (translation along x, y, z of the navigation
    frame, rotation about its up axis through its origin) in the tangent of
    one variable of this kind at `value`: a (dim, 4) matrix."""
    N = np.zeros((_dim(value), 4))
    if kind == "pose":
        N[3:, :3] = value.rotation().matrix().T
    elif kind == "point":
        N[:, :3] = np.eye(3)
    N[:, 3] = rotation_about_up(kind, value)
    return N


def rotation_about_up(kind: str, value) -> np.ndarray:
    """The last of `directions` alone, the one an `AnchoredMarginal` keeps."""
    if kind == "pose":
        Rt = value.rotation().matrix().T
        return np.r_[Rt @ UP, Rt @ _up_cross(value.translation())]
    if kind in ("velocity", "point"):
        return _up_cross(value)
    if kind == "invariant":
        return np.zeros(_dim(value))
    raise ValueError(f"unknown variable kind {kind!r} (one of {', '.join(KINDS)})")


def _up_cross(p) -> np.ndarray:
    """UP x p (np.cross costs thirty times more, and a marginal has hundreds of points)."""
    return np.array([-p[1], p[0], 0.0])


def _dim(value) -> int:
    if isinstance(value, (gtsam.Pose3, gtsam.imuBias.ConstantBias)):
        return 6
    return int(np.size(value))


def _reader(kind: str, values: gtsam.Values, key: int) -> str:
    if kind in _READ:
        return _READ[kind]
    for getter in ("atConstantBias", "atPoint3", "atVector", "atDouble"):
        try:
            getattr(values, getter)(key)
            return getter
        except RuntimeError:
            continue
    raise TypeError(f"no reader for the value of key {gtsam.DefaultKeyFormatter(key)}")


def _local(a, b) -> tuple[np.ndarray, np.ndarray | None]:
    """b - a in a's tangent (GTSAM's localCoordinates), with its derivative in b's tangent."""
    if isinstance(a, gtsam.Pose3):
        d = a.localCoordinates(b)
        return d, gtsam.Pose3.LogmapDerivative(d)
    if isinstance(a, gtsam.imuBias.ConstantBias):
        return a.localCoordinates(b), None
    d = np.atleast_1d(np.asarray(b, float) - np.asarray(a, float))
    return d, None


class AnchoredMarginal:
    """A marginal (a `gtsam.GaussianFactor` on the tangent at `point`, whitened:
    error(x) = A local(point, x) - b, Hessian H = A'A) and what it knows of the
    rotation about up there.

    Its anchored Jacobian at x is J = A M with M = D + (n0 - D n) w', where D is
    the derivative of local at x (the identity but for poses), n and n0 the
    rotation about up (`rotation_about_up`) at x and at `point`, and
    w = n / |n|^2: J n = A n0, and J v = A D v for every v orthogonal to n.
    `at(x)` gives the Gaussian factor of that linearization, G = M'HM,
    g = -M'(H d - eta), in Hessian form: with E = M - I of rank k (one for the
    rotation, six for each pose), G - H is a symmetric term of rank up to 2k,
    added to H as Jacobian rows of positive and of negative weight."""

    def __init__(self, factor: gtsam.GaussianFactor, point: gtsam.Values, kinds: dict[int, str]):
        # held for the object's life: `_linear` reads it, and freed with only the container holding
        # it, the `cameras` tests' runs diverged: the container does not keep it alive
        self.hessian = factor if isinstance(factor, gtsam.HessianFactor) else gtsam.HessianFactor(factor)
        self.keys = [int(k) for k in self.hessian.keys()]
        self.kinds = [kinds[k] for k in self.keys]
        self.getters = [_reader(kind, point, k) for kind, k in zip(self.kinds, self.keys)]
        self.point = [getattr(point, g)(k) for g, k in zip(self.getters, self.keys)]
        dims = [_dim(v) for v in self.point]
        self.offsets = np.cumsum([0] + dims)
        self._H = self.hessian.information()   # read once: a copy of up to 750 x 750
        self._eta = np.ravel(self.hessian.linearTerm())
        if self.offsets[-1] != self._H.shape[0]:
            raise ValueError("the marginal's columns do not match its variables' dimensions")
        self._linear = gtsam.LinearContainerFactor(self.hessian, point)
        self.n0 = self._rotation(self.point)
        self._read = self.point   # where `at` last read it

    def _rotation(self, values: list) -> np.ndarray:
        return np.concatenate([rotation_about_up(kind, v) for kind, v in zip(self.kinds, values)])

    def values(self, x: gtsam.Values) -> list:
        return [getattr(x, g)(k) for g, k in zip(self.getters, self.keys)]

    def at(self, x: gtsam.Values) -> gtsam.LinearContainerFactor:
        """The anchored linearization at x, held at x (a `LinearContainerFactor`
        that linearized at x gives it, and elsewhere shifts its linear term)."""
        base = self._linear.linearize(x)   # H, -(H d - eta), |A d - b|^2: the marginal read at x as it is
        vals = self.values(x)
        self._read = vals
        parts = [_local(a, v) for a, v in zip(self.point, vals)]
        U, V = self._low_rank(vals, parts)
        if U.shape[1] == 0:
            return gtsam.LinearContainerFactor(base, x)
        H = self._H
        h = H @ np.concatenate([p[0] for p in parts]) - self._eta
        # M'HM - H = V (U'HU) V' + V (HU)' + (HU) V' = B S B' with B = [V, HU]
        Y = H @ U
        k = U.shape[1]
        S = np.block([[U.T @ Y, np.eye(k)], [np.eye(k), np.zeros((k, k))]])
        Q, R = np.linalg.qr(np.hstack([V, Y]))
        lam, W = np.linalg.eigh(R @ S @ R.T)
        rows = (Q @ W).T * np.sqrt(np.abs(lam))[:, None]
        top = float(np.abs(lam).max(initial=0.0))
        pos, neg = rows[lam > 1e-12 * top], rows[lam < -1e-12 * top]
        # -M'h = -h - V (U'h): -h is base's; the rest as one row in each set, whose Hessians cancel
        gc = -V @ (U.T @ h)
        size = float(np.linalg.norm(gc))
        bpos, bneg = np.zeros(len(pos)), np.zeros(len(neg))
        if size > 0:
            t = np.sqrt(top) if top > 0 else 1.0   # rows of the size of the others
            row = gc / size * t
            pos, neg = np.vstack([pos, row]), np.vstack([neg, row])
            bpos, bneg = np.r_[bpos, size / (2 * t)], np.r_[bneg, -size / (2 * t)]
        g = gtsam.GaussianFactorGraph()
        g.push_back(base)
        if len(pos):
            g.push_back(gtsam.HessianFactor(self._rows(pos, bpos, x)))
        if len(neg):
            g.push_back(gtsam.HessianFactor(self._rows(neg, bneg, x)).negate())
        return gtsam.LinearContainerFactor(gtsam.HessianFactor(g), x)

    def read_elsewhere(self, x: gtsam.Values) -> bool:
        """Whether x moves a variable from where `at` last read the marginal."""
        for a, v in zip(self._read, self.values(x)):
            if not (a.equals(v, 0.0) if hasattr(a, "equals") else np.array_equal(a, v)):
                return True
        return False

    def _low_rank(self, vals: list, parts) -> tuple[np.ndarray, np.ndarray]:
        """E = M - I = U V' (columns: (D - I) and the identity for each pose block, then n0 - D n and w)."""
        N = int(self.offsets[-1])
        us, vs = [], []
        Dn = self._rotation(vals)
        n = Dn.copy()
        for i, (_, D) in enumerate(parts):
            if D is not None:
                s = slice(self.offsets[i], self.offsets[i + 1])
                u, v = np.zeros((N, D.shape[0])), np.zeros((N, D.shape[0]))
                u[s], v[s] = D - np.eye(D.shape[0]), np.eye(D.shape[0])
                us.append(u)
                vs.append(v)
                Dn[s] = D @ n[s]
        nn = float(n @ n)
        if nn > 0.0:   # something the rotation moves (not biases alone)
            us.append((self.n0 - Dn)[:, None])
            vs.append((n / nn)[:, None])
        if not us:
            return np.zeros((N, 0)), np.zeros((N, 0))
        return np.hstack(us), np.hstack(vs)

    def _rows(self, rows: np.ndarray, b: np.ndarray, x: gtsam.Values) -> gtsam.JacobianFactor:
        """A JacobianFactor over the keys with these dense rows and right-hand side (made by
        linearizing a CustomFactor: the wrapper builds no Jacobian of many keys otherwise)."""
        off = self.offsets

        def err(this, v, H=None):
            if H is not None:
                for i in range(len(self.keys)):
                    H[i] = rows[:, off[i]:off[i + 1]]
            return -b   # the Jacobian factor's right-hand side is minus the error
        f = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(b)), self.keys, err)
        return f.linearize(x)


def anchored(factor: gtsam.GaussianFactor, point: gtsam.Values,
             kind_of: Callable[[int], str | None]) -> AnchoredMarginal | None:
    """The factor made at `point`, to be read anchored elsewhere, or None when a variable's
    kind is not known (it is then left as it is: a `LinearContainerFactor` with its fixed
    Jacobian)."""
    kinds = {}
    for k in factor.keys():
        kind = kind_of(int(k))
        if kind is None:
            return None
        kinds[int(k)] = kind
    return AnchoredMarginal(factor, point, kinds)
