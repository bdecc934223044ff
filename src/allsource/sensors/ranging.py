"""Ranging device: range to a beacon at a known position. One reading per beacon:
    value = [range_m, beacon_e, beacon_n, beacon_u]
range (m) from the sensor (body pose composed with the extrinsic) to the
beacon, whose position (navigation frame, m) comes in the reading.

GTSAM's RangeFactor3D / RangeFactorWithTransform3D (Pose3 to Point3): each
beacon is a variable owned by this plugin, made once per beacon position and
pinned by a tight prior (`beacon_sigma_m`), since GTSAM's range factors take
both ends as variables. A reading's covariance (4x4) contributes only its
[0, 0] entry."""

from __future__ import annotations

from collections import deque
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..api import NoiseParams, SensorInfo, SensorPlugin
from ..factors.mixture_range import mixture_range_factor
from ..noise.scalar_mixture import ScalarMixture


class RangingNoise(NoiseParams):
    sigma_m: float = Field(0.5, gt=0, description="range noise, m")
    beacon_sigma_m: float = Field(1e-3, gt=0, description="prior sigma of a beacon position, m")


class RangeMixture(BaseModel):
    """`params.mixture`: the range residual as a Gaussian mixture (noise/scalar_mixture.py)."""
    model_config = ConfigDict(extra="forbid")
    kind: Literal["sum", "max"] = "sum"
    components: list[tuple[float, float, float]] = Field(
        default_factory=lambda: [(0.7, 0.0, 0.3), (0.3, 1.0, 3.0)],
        description="initial (weight, mean m, sigma m) of each component; a positive mean is a "
        "biased (non-line-of-sight) one")
    adapt: bool = Field(True, description="refit the components by EM to the sensor's recent residuals")
    window: int = Field(500, ge=20, description="residuals the refit uses")
    every: int = Field(100, ge=1, description="readings between refits")


class RangingSensor(SensorPlugin):
    type_name = "ranging"
    info = SensorInfo("unary", "global", ("position",), 3)
    Noise = RangingNoise
    value_size = 4

    def __init__(self, config, rig):
        super().__init__(config, rig)
        self._T_bs = config.extrinsic.pose3()
        self._plain = np.allclose(config.extrinsic.translation, 0) and np.allclose(config.extrinsic.rpy_deg, 0)
        self._beacons: dict[tuple, int] = {}
        mix = (config.params or {}).get("mixture")
        try:
            self._mix_cfg = RangeMixture.model_validate(mix) if mix is not None else None
        except Exception as e:
            raise ValueError(f"params.mixture: {e}") from None
        if self._mix_cfg is not None:
            c = np.array(self._mix_cfg.components, float)
            self.mixture = ScalarMixture(c[:, 0] / c[:, 0].sum(), c[:, 1], c[:, 2], self._mix_cfg.kind)
            self._residuals: deque = deque(maxlen=self._mix_cfg.window)
            self._pending: list = []   # (state, range, beacon) until the state is solved
            self._since_fit = 0
            self.refits = 0

    def check(self, m):
        if not 0.0 <= m.value[0] < 1e7:
            return f"range {m.value[0]:.1f} m out of range"
        return None

    def _beacon_key(self, b: np.ndarray, ctx, out: list) -> int:
        tag = tuple(np.round(b, 3))
        k = self._beacons.get(tag)
        if k is None:
            k = self._beacons[tag] = ctx.new_key(3, persistent=True)
            ctx.insert_value(k, np.asarray(b, float))
            out.append(gtsam.PriorFactorPoint3(k, np.asarray(b, float),
                                               gtsam.noiseModel.Isotropic.Sigma(3, self.noise.beacon_sigma_m)))
        return k

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        out: list = []
        kb = self._beacon_key(m.value[1:4], ctx, out)
        c = m.covariance_matrix()
        sig = float(np.sqrt(c[0, 0])) if c is not None else self.noise.sigma_m
        noise = self.noise_model([sig])
        r = float(m.value[0])
        if self._mix_cfg is not None:
            self._learn(m, ctx, s, r)
            out.append(mixture_range_factor(s.pose, kb, r, np.asarray(self.config.extrinsic.translation, float),
                                            self.mixture))
            return out
        if self._plain:
            out.append(gtsam.RangeFactor3D(s.pose, kb, r, noise))
        else:
            out.append(gtsam.RangeFactorWithTransform3D(s.pose, kb, r, noise, self._T_bs))
        return out

    def _learn(self, m, ctx, s, r: float) -> None:
        """Remember the reading; its residual is taken once its state is solved."""
        self._pending.append((s, r, np.asarray(m.value[1:4], float)))

    def before_update(self, ctx, horizon: float) -> None:
        """Residuals of the readings whose states are solved; refit the mixture every so often."""
        if self._mix_cfg is None:
            return
        arm = np.asarray(self.config.extrinsic.translation, float)
        keep = []
        for s, r, b in self._pending:
            est = ctx.estimate(s) if ctx.in_window(s) else None
            if est is None:
                if ctx.in_window(s):
                    keep.append((s, r, b))
                continue
            pa = est[0].translation() + est[0].rotation().matrix() @ arm
            self._residuals.append(r - float(np.linalg.norm(pa - b)))
            self._since_fit += 1
        self._pending = keep
        cfg = self._mix_cfg
        if cfg.adapt and self._since_fit >= cfg.every and len(self._residuals) >= cfg.window // 2:
            new = self.mixture.fit(np.array(self._residuals))
            # in place: the factors made before share this object and take the new components
            self.mixture.w, self.mixture.mu, self.mixture.sigma = new.w, new.mu, new.sigma
            self._since_fit = 0
            self.refits += 1
