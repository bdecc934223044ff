"""Gaussian mixtures on a scalar residual, fitted by EM to the sensor's own
residuals (libRSF's self-tuning mixtures, for ranges through walls and
non-line-of-sight signals).

A component k has a weight w_k, a mean mu_k and a sigma s_k on the residual
e = measured - predicted; a component with a positive mean is a biased one
(a range that came the long way). Two ways to use it in least squares:

- `sum` (EM, the default): at each linearization the responsibilities
  g_k = w_k N(e; mu_k, s_k) / sum_j w_j N(e; mu_j, s_j) are computed and the
  residual is the stacked [sqrt(g_k) (e - mu_k) / s_k]_k, the weights held
  constant in the Jacobian: the M-step of EM;
- `max` (Olson and Agarwal's max-mixture): only the most likely component.

A component after the first may be a Cauchy one (`nlos_family: cauchy`):
log density log w_k - log(pi s_k) - log(1 + d^2), d = (e - mu_k) / s_k, a far
tail that is not quadratic (a Gaussian mixture's cost grows as d^2 at its
widest component, while NLOS errors in an urban canyon reach tens of sigmas).
Its row also carries the IRLS weight 2 / (1 + d^2) of log(1 + d^2), held
constant in the Jacobian like the responsibility, and EM fits it as a Student
t with one degree of freedom (the same weight on each residual). Or the whole
mixture's cost may be wrapped in GTSAM's Cauchy (`tail_cauchy`): the stacked
rows' norm is about the residual in units of the responsible component's
sigma, far out the widest's, and beyond the threshold the cost grows as a log.

`fit` is a 1-D EM over a window of residuals; the sensor refits as the run
goes, so the components follow the data (docs/sensors.md, ranging). Where
the residuals come from (`source`): `stream`, each reading's residual taken
once, when its state is first solved; `window`, as libRSF's self-tuning
mixtures do (Pfeifer and Protzel, ICRA 2019), the readings still in the
smoother's window re-evaluated at the current estimate at every refit, the
older ones at their last value.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

_LOG2PI = np.log(2 * np.pi)
_LOGPI = np.log(np.pi)


def posterior_weights(log_terms, kind: Literal["sum", "max"] = "sum") -> np.ndarray:
    """The E-step shared by every mixture here (this scalar one, the
    magnetometer's position peaks): from unnormalised log densities
    log w_k N_k, the responsibilities (sum) or the one-hot most likely
    component (max: Olson and Agarwal's max-mixture). Along the last axis."""
    lg = np.asarray(log_terms, float)
    if kind == "max":
        out = np.zeros_like(lg)
        np.put_along_axis(out, np.argmax(lg, axis=-1)[..., None], 1.0, axis=-1)
        return out
    g = np.exp(lg - lg.max(axis=-1, keepdims=True))
    return g / g.sum(axis=-1, keepdims=True)


@dataclass
class ScalarMixture:
    w: np.ndarray
    mu: np.ndarray
    sigma: np.ndarray
    kind: Literal["sum", "max"] = "sum"
    cauchy: np.ndarray | None = None   # per component: a Cauchy one (None: all Gaussian)
    tail: float | None = None          # threshold of GTSAM's Cauchy around the stacked rows (None: none)

    def __post_init__(self):
        if self.cauchy is None:
            self.cauchy = np.zeros(len(self.w), bool)

    @property
    def k(self) -> int:
        return len(self.w)

    def noise_model(self, rows: int) -> gtsam.noiseModel.Base:
        """The noise model of a factor whose `rows` are this mixture's whitened ones."""
        unit = gtsam.noiseModel.Unit.Create(rows)
        if self.tail is None:
            return unit
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(self.tail), unit)

    def _z(self, e) -> np.ndarray:
        return (np.atleast_1d(np.asarray(e, float))[:, None] - self.mu) / self.sigma

    def log_densities(self, e) -> np.ndarray:
        """(N, K) log w_k p_k(e): a Gaussian's, or a Cauchy's for a Cauchy component."""
        z = self._z(e)
        out = np.log(self.w) - 0.5 * z * z - np.log(self.sigma) - 0.5 * _LOG2PI
        if self.cauchy.any():
            out = np.where(self.cauchy, np.log(self.w) - np.log1p(z * z) - np.log(self.sigma) - _LOGPI, out)
        return out

    def _irls(self, e) -> np.ndarray:
        """(N, K) each component's IRLS weight at e: 1 for a Gaussian, 2 / (1 + d^2) for a Cauchy."""
        z = self._z(e)
        return np.where(self.cauchy, 2.0 / (1.0 + z * z), 1.0)

    def weights(self, e: float) -> np.ndarray:
        """Responsibilities (sum) or the one-hot most likely component (max) at e."""
        return posterior_weights(self.log_densities(e)[0], self.kind)

    def row_weights(self, e) -> np.ndarray:
        """(N, K) the weights a factor holds in its Jacobian: the responsibility
        (or the one-hot component), times a Cauchy component's IRLS weight."""
        g = posterior_weights(self.log_densities(e), self.kind)
        return g * self._irls(e) if self.cauchy.any() else g

    def fit(self, e, iterations: int = 30, min_sigma: float = 1e-3, zero_first: bool = False,
            max_first_sigma: float | None = None) -> "ScalarMixture":
        """EM from this mixture as the start; returns the refitted one (same kind).
        zero_first: the first component's mean stays 0 (an unbiased core)."""
        e = np.asarray(e, float)
        w, mu, s = self.w.copy(), self.mu.copy(), self.sigma.copy()
        for _ in range(iterations):
            m = ScalarMixture(w, mu, s, cauchy=self.cauchy)
            lg = m.log_densities(e)
            g = np.exp(lg - lg.max(axis=1, keepdims=True))
            g /= g.sum(axis=1, keepdims=True)
            n = g.sum(axis=0) + 1e-12
            w = n / n.sum()
            gu = g * m._irls(e)   # a Cauchy component: the t's latent precision on each residual
            mu = (gu * e[:, None]).sum(axis=0) / (gu.sum(axis=0) + 1e-12)
            if zero_first:
                mu[0] = 0.0
            s = np.sqrt(np.maximum((gu * (e[:, None] - mu) ** 2).sum(axis=0) / n, min_sigma ** 2))
            if max_first_sigma is not None:
                s[0] = min(s[0], max_first_sigma)
        return ScalarMixture(np.maximum(w, 1e-6) / np.maximum(w, 1e-6).sum(), mu, s, self.kind, self.cauchy,
                             self.tail)


class MixtureParams(BaseModel):
    """`params.mixture` of a sensor with a scalar residual (ranging: in metres;
    pseudorange: in units of each reading's sigma)."""
    model_config = ConfigDict(extra="forbid")
    kind: Literal["sum", "max"] = "sum"
    components: list[tuple[float, float, float]] = Field(
        default_factory=lambda: [(0.7, 0.0, 0.3), (0.3, 1.0, 3.0)],
        description="initial (weight, mean, sigma) of each component; a positive mean is a biased "
        "(non-line-of-sight) one")
    adapt: bool = Field(True, description="refit the components by EM to the sensor's recent residuals")
    window: int = Field(500, ge=20, description="residuals the refit uses")
    every: int = Field(100, ge=1, description="readings between refits")
    source: Literal["stream", "window"] = Field("stream", description=(
        "stream: each reading's residual once, when its state is first solved; window: the readings "
        "still in the smoother's window re-evaluated at the current estimate at each refit (libRSF's "
        "way), the older ones at their last value"))
    zero_core: bool = Field(True, description=(
        "keep the first component's mean at 0 in the refits: the line-of-sight core of an unbiased "
        "sensor (learning from residuals against its own estimate, a free core mean drifts)"))
    max_core_sigma: float | None = Field(None, gt=0, description=(
        "largest sigma of the first (core) component in the refits (None: free)"))
    min_sigma: float = Field(1e-3, gt=0, description=(
        "smallest component sigma a refit may give: residuals of a fitted graph understate the noise "
        "(the estimate absorbs part of it, and errors correlated in time look like precision)"))
    nlos_family: Literal["gaussian", "cauchy"] = Field("gaussian", description=(
        "the family of the components after the first (the core stays Gaussian): cauchy gives them a "
        "far tail that is not quadratic, for errors tens of sigmas out"))
    tail_cauchy: float | None = Field(None, gt=0, description=(
        "wrap the mixture's cost in GTSAM's Cauchy at this threshold, in units of the responsible "
        "component's sigma (far out, the widest's): beyond it the cost grows as a log (None: no wrap)"))

    def mixture(self) -> ScalarMixture:
        c = np.array(self.components, float)
        if c.ndim != 2 or c.shape[1] != 3 or np.any(c[:, 0] <= 0) or np.any(c[:, 2] <= 0):
            raise ValueError("components are (weight > 0, mean, sigma > 0) triples")
        cauchy = np.arange(len(c)) > 0 if self.nlos_family == "cauchy" else None
        return ScalarMixture(c[:, 0] / c[:, 0].sum(), c[:, 1], c[:, 2], self.kind, cauchy, self.tail_cauchy)


class AdaptiveMixture:
    """A sensor's mixture and its self-tuning: a reading is held (`hold`) until
    its state is solved, then its residual goes in (`learn`), and every
    `every` residuals, once half a window is there, the components are refitted
    by EM in place (the factors made before share the object and take the new
    components at their next linearization)."""

    def __init__(self, cfg: MixtureParams):
        self.cfg = cfg
        self.mixture = cfg.mixture()
        self.residuals: deque = deque(maxlen=cfg.window)
        self.since_fit = 0
        self.refits = 0
        self.pending: list = []   # (state, data) of readings whose state is not solved yet
        self.live: list = []      # source window: [state, data, last residual] of solved readings in the window

    def hold(self, state, *data) -> None:
        self.pending.append((state, data))

    def learn(self, ctx, residual) -> None:
        """Take the residuals of the held readings whose states are solved,
        `residual((pose, velocity), *data)` (None: not solvable yet, kept); a
        reading whose state left the window unsolved is dropped. Then refit if
        due."""
        keep = []
        for s, data in self.pending:
            if not ctx.in_window(s):
                continue
            est = ctx.estimate(s)
            r = None if est is None else residual(est, *data)
            if r is None:
                keep.append((s, data))
            elif self.cfg.source == "window":
                self.live.append([s, data, float(r)])
                self.since_fit += 1
            else:
                self.add(r)
        self.pending = keep
        if self.cfg.source == "window":
            self._reevaluate(ctx, residual)
        self.maybe_refit()

    def _reevaluate(self, ctx, residual) -> None:
        """The window's solved readings at the current estimate; those whose
        state left the window join the fixed residuals at their last value."""
        live = []
        for item in self.live:
            s, data, _ = item
            est = ctx.estimate(s) if ctx.in_window(s) else None
            r = None if est is None else residual(est, *data)
            if r is None:
                self.residuals.append(item[2])
            else:
                item[2] = float(r)
                live.append(item)
        self.live = live

    def _fit_input(self) -> np.ndarray:
        """The window's newest readings, then the fixed residuals before them, `window` in all."""
        recent = [item[2] for item in self.live][-self.cfg.window:]
        older = list(self.residuals)[max(len(self.residuals) - (self.cfg.window - len(recent)), 0):]
        return np.array(older + recent, float)

    def add(self, r: float) -> None:
        self.residuals.append(float(r))
        self.since_fit += 1

    def maybe_refit(self) -> bool:
        c = self.cfg
        if not (c.adapt and self.since_fit >= c.every):
            return False
        e = self._fit_input()
        if len(e) < c.window // 2:
            return False
        new = self.mixture.fit(e, min_sigma=c.min_sigma, zero_first=c.zero_core, max_first_sigma=c.max_core_sigma)
        self.mixture.w, self.mixture.mu, self.mixture.sigma = new.w, new.mu, new.sigma
        self.since_fit = 0
        self.refits += 1
        return True


# the rig's `mixture` on any sensor type: in units of each residual row's stated sigma, an
# unbiased core at that sigma (a floor for the refits) and a wide component whose mean the
# refits may move (a skew the data shows)
GENERIC_MIXTURE = {"components": [(0.8, 0.0, 1.0), (0.2, 0.0, 5.0)], "min_sigma": 1.0}


def make_mixture(raw, defaults: dict | None = None, where: str = "mixture") -> AdaptiveMixture | None:
    """A mixture setting (None or false: none; true or {}: the defaults, a
    sensor type's own over MixtureParams'), or ValueError naming the problem."""
    if raw is None or raw is False:
        return None
    if raw is True:
        raw = {}
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: a mapping of settings or true, got {raw!r}")
    raw = {**(defaults or {}), **raw}
    try:
        return AdaptiveMixture(MixtureParams.model_validate(raw))
    except ValidationError as e:
        raise ValueError(f"{where}: " + "; ".join(
            f"{'.'.join(map(str, x['loc'])) or 'value'}: {x['msg']}" for x in e.errors())) from None
    except ValueError as e:   # ours (components)
        raise ValueError(f"{where}: {e}") from None


def parse_mixture(params: dict | None, defaults: dict | None = None) -> AdaptiveMixture | None:
    """The sensor's `params.mixture` (ranging, pseudorange: their own factors)."""
    return make_mixture((params or {}).get("mixture"), defaults, "params.mixture")
