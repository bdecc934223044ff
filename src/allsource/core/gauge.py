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

`AnchoredMarginal` holds such a factor as a nonlinear one: its error is the
linear factor's at the point it was made (as `gtsam.LinearContainerFactor`
reads it), and its Jacobian at any point answers a rotation of the whole map
about the up axis through the navigation frame's origin as it did there,
every direction orthogonal to that with the error's own derivative (the
observability-constrained Jacobian of OC-VINS, Hesch et al. 2014). That
rotation's direction in a variable's tangent carries the variable's position
(a lever arm of tens to hundreds of metres), so it is where a fixed Jacobian
goes most wrong. Anchoring the three translations as well is more accurate
but leaves the window's position held by the first prior alone, which the
`cameras` scenario's Cholesky then found indeterminate (QR took over, at
twice the cost); so did anchoring the heading apart from the translations
(benchmarks/results/2026-12-21-gauge-anchored-marginal.md).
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
        return np.r_[Rt @ UP, Rt @ np.cross(UP, value.translation())]
    if kind in ("velocity", "point"):
        return np.cross(UP, value)
    if kind == "invariant":
        return np.zeros(_dim(value))
    raise ValueError(f"unknown variable kind {kind!r} (one of {', '.join(KINDS)})")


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
    """`factor`: the `_Anchored` model below as a `gtsam.CustomFactor`. The
    factor's callback holds the model, not this object, so no reference cycle
    runs through GTSAM (Python's collector cannot see into it: a cycle there
    kept every refreshed marginal, 100 MB in 180 s of the `cameras` scenario)."""

    def __init__(self, factor: gtsam.GaussianFactor, point: gtsam.Values, kinds: dict[int, str]):
        self.model = _Anchored(factor, point, kinds)
        self.factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(self.model.A.shape[0]), self.model.keys,
                                         self.model.error)

    def __getattr__(self, name):
        return getattr(self.model, name)


class _Anchored:
    """A marginal factor (`gtsam.GaussianFactor` on the tangent at `point`)
    as a nonlinear factor whose answer to the rotation about up stays that at
    `point`.

    error(x) = A local(point, x) - b. Its Jacobian at x is A n(point) along
    n(x), the rotation about up (`directions(...)[:, 3]`), and A D(x) (D: the
    derivative of local at x, the identity but for poses) on every direction
    orthogonal to n(x), so a window relinearized around it gains no heading
    information from it.
    """

    def __init__(self, factor: gtsam.GaussianFactor, point: gtsam.Values, kinds: dict[int, str]):
        jf = gtsam.JacobianFactor(factor)
        self.keys = [int(k) for k in jf.keys()]
        self.A, self.b = jf.jacobian()   # whitened
        self.kinds = [kinds[k] for k in self.keys]
        self.getters = [_reader(kind, point, k) for kind, k in zip(self.kinds, self.keys)]
        self.point = [getattr(point, g)(k) for g, k in zip(self.getters, self.keys)]
        dims = [_dim(v) for v in self.point]
        self.offsets = np.cumsum([0] + dims)
        if self.offsets[-1] != self.A.shape[1]:
            raise ValueError("the marginal's columns do not match its variables' dimensions")
        # A n(point) for the rotation about up: what it knows of the heading, kept at every point
        self.response = self.A @ self._rotation(self.point)

    def _rotation(self, values: list) -> np.ndarray:
        return np.concatenate([rotation_about_up(kind, v) for kind, v in zip(self.kinds, values)])

    def values(self, x: gtsam.Values) -> list:
        return [getattr(x, g)(k) for g, k in zip(self.getters, self.keys)]

    def error(self, this, x: gtsam.Values, H=None):
        vals = self.values(x)
        parts = [_local(a, v) for a, v in zip(self.point, vals)]
        err = self.A @ np.concatenate([p[0] for p in parts]) - self.b
        if H is not None:
            J = self.jacobian(vals, parts)
            for i in range(len(self.keys)):
                H[i] = J[:, self.offsets[i]:self.offsets[i + 1]]
        return err

    def jacobian(self, vals: list, parts=None) -> np.ndarray:
        """The Jacobian at the variables' values `vals` (in key order)."""
        if parts is None:
            parts = [_local(a, v) for a, v in zip(self.point, vals)]
        AD = self.A.copy()
        for i, (_, D) in enumerate(parts):
            if D is not None:
                s = slice(self.offsets[i], self.offsets[i + 1])
                AD[:, s] = self.A[:, s] @ D
        n = self._rotation(vals)
        nn = float(n @ n)
        if nn == 0.0:   # nothing the rotation moves (biases alone)
            return AD
        # along the rotation the response where it was made; orthogonal to it the derivative here
        return AD + np.outer(self.response - AD @ n, n / nn)


def anchored(factor: gtsam.GaussianFactor, point: gtsam.Values,
             kind_of: Callable[[int], str | None]) -> AnchoredMarginal | None:
    """The factor anchored at `point`, or None when a variable's kind is not known
    (it is then left as it is: a `LinearContainerFactor` with its fixed Jacobian)."""
    kinds = {}
    for k in factor.keys():
        kind = kind_of(int(k))
        if kind is None:
            return None
        kinds[int(k)] = kind
    return AnchoredMarginal(factor, point, kinds)
