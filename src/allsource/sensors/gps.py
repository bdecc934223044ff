"""GPS position fix. Value: [e, n, u] antenna position in the navigation
frame (m). Geodetic fixes are converted by the sources (pymap3d)."""

from __future__ import annotations

import gtsam
import numpy as np
from pydantic import Field

from ..api import NoiseParams, SensorInfo, SensorPlugin


class GpsNoise(NoiseParams):
    sigma_h: float = Field(2.0, gt=0, description="horizontal sigma, m")
    sigma_v: float | None = Field(None, gt=0, description="vertical sigma, m (default: sigma_h)")


class GpsSensor(SensorPlugin):
    type_name = "gps"
    info = SensorInfo("unary", "global", ("position",), 3)
    Noise = GpsNoise
    value_size = 3

    def check(self, m):
        d = float(np.linalg.norm(m.value))
        if d > self.rig.estimator.max_distance_m:
            hint = " (ECEF coordinates given as ENU?)" if 6.2e6 < d < 6.5e6 else ""
            return f"position {d:.4g} m from the rig origin, beyond max_distance_m{hint}"
        return None

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        n = self.noise
        sig = [n.sigma_h, n.sigma_h, n.sigma_v or n.sigma_h]
        arm = np.asarray(self.config.extrinsic.translation, float)
        model = self.noise_model(sig, m)
        if np.any(arm != 0):
            return [gtsam.GPSFactorArm(s.pose, m.value, arm, model)]
        return [gtsam.GPSFactor(s.pose, m.value, model)]
