"""3-axis magnetometer, map matching: the front end compares the measured
field with a pre-built map and reports up to 20 candidate positions (signal
peaks), at most one of them true (paper III-B.6).
    value = [e_1, n_1, u_1, e_2, n_2, u_2, ...]   (K <= max_peaks candidates, m, navigation frame)
of the sensor position (body origin + extrinsic translation). The factor is
a Gaussian mixture over the candidates plus a "none is true" hypothesis,
re-weighted at every linearisation (EM, noise/mixture.py). A reading's
covariance (3K x 3K), when given, supplies the per-peak covariance from its
first 3x3 block."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from ..noise.mixture import MixturePositionFactor
from ..api import NoiseParams, SensorInfo, SensorPlugin


class MagnetometerNoise(NoiseParams):
    sigma_h: float = Field(3.0, gt=0, description="horizontal sigma of a peak, m")
    sigma_v: float | None = Field(None, gt=0, description="vertical sigma of a peak, m (default: sigma_h)")
    null_weight: float = Field(0.05, ge=0, lt=1, description="prior probability that no peak is true")
    null_sigma_m: float = Field(100.0, gt=0, description="spread of the no-peak hypothesis, m")
    max_peaks: int = Field(20, ge=1)
    mixture_kind: Literal["sum", "max"] = Field("sum", description=(
        "sum: EM responsibilities over the peaks (the paper's); max: the most likely peak only"))


class MagnetometerSensor(SensorPlugin):
    type_name = "magnetometer"
    info = SensorInfo("unary", "global", ("position",), 3)
    Noise = MagnetometerNoise
    gaussian = False   # a mixture over the map's peaks: it bounds its own influence
    value_size = None
    # 10 Hz fixes would triple the states of a camera rig; the nearest state, bridged by its
    # velocity, gives the same answer (paper III-C makes a state per reading: attach: own_state)
    attach_modes = ("nearest", "own_state")

    def check(self, m):
        n = m.value.size
        if n == 0 or n % 3:
            return f"value of {n} numbers is not a list of 3D peaks"
        if n // 3 > self.noise.max_peaks:
            return f"{n // 3} peaks (more than max_peaks={self.noise.max_peaks})"
        return None

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        dt = ctx.offset(m.t_valid)
        n = self.noise
        c = m.covariance_matrix()
        cov = c[:3, :3] if c is not None else np.diag(np.square([n.sigma_h, n.sigma_h, n.sigma_v or n.sigma_h]))
        K = m.value.size // 3
        f = MixturePositionFactor(s.pose, m.value.reshape(K, 3), cov, self.noise_model(np.ones(3 * K)),
                                  arm=self.config.extrinsic.translation, null_weight=n.null_weight,
                                  null_sigma=n.null_sigma_m, vel_key=s.vel if dt else None, dt=dt,
                                  kind=n.mixture_kind)
        return [f.factor]
