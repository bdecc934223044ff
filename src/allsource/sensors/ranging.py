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

import gtsam
import numpy as np
from pydantic import Field

from ..api import NoiseParams, SensorInfo, SensorPlugin
from ..factors.mixture_range import mixture_range_factor
from ..noise.scalar_mixture import parse_mixture


class RangingNoise(NoiseParams):
    sigma_m: float = Field(0.5, gt=0, description="range noise, m")
    beacon_sigma_m: float = Field(1e-3, gt=0, description="prior sigma of a beacon position, m")


class RangingSensor(SensorPlugin):
    noise_mixture = False
    noise_mixture_note = "use params.mixture: a range mixture in metres"
    type_name = "ranging"
    info = SensorInfo("unary", "global", ("position",), 3)
    Noise = RangingNoise
    value_size = 4

    def __init__(self, config, rig):
        super().__init__(config, rig)
        self._T_bs = config.extrinsic.pose3()
        self._plain = np.allclose(config.extrinsic.translation, 0) and np.allclose(config.extrinsic.rpy_deg, 0)
        self._beacons: dict[tuple, int] = {}
        self.adaptive = parse_mixture(config.params)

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
        if self.adaptive is not None:
            self.adaptive.hold(s, r, np.asarray(m.value[1:4], float))
            out.append(mixture_range_factor(s.pose, kb, r, np.asarray(self.config.extrinsic.translation, float),
                                            self.adaptive.mixture))
            return out
        if self._plain:
            out.append(gtsam.RangeFactor3D(s.pose, kb, r, noise))
        else:
            out.append(gtsam.RangeFactorWithTransform3D(s.pose, kb, r, noise, self._T_bs))
        return out

    def before_update(self, ctx, horizon: float) -> None:
        """Residuals of the readings whose states are solved; refit the mixture every so often."""
        if self.adaptive is None:
            return
        arm = np.asarray(self.config.extrinsic.translation, float)
        self.adaptive.learn(ctx, lambda est, r, b: r - float(np.linalg.norm(est[0].transformFrom(arm) - b)))

    @property
    def mixture(self):
        return None if self.adaptive is None else self.adaptive.mixture

    @property
    def refits(self) -> int:
        return 0 if self.adaptive is None else self.adaptive.refits
