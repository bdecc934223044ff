"""Odometer: forward speed along the sensor's x axis. Value: [speed_mps]."""

from __future__ import annotations

from pydantic import Field

from ..factors.speed import speed_factor
from ..api import NoiseParams, SensorInfo, SensorPlugin


class OdometerNoise(NoiseParams):
    sigma_mps: float = Field(0.1, gt=0)


class OdometerSensor(SensorPlugin):
    type_name = "odometer"
    info = SensorInfo("unary", "differential", ("speed",), 1)
    Noise = OdometerNoise
    value_size = 1

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        R_bs = self.config.extrinsic.pose3().rotation().matrix()
        return [speed_factor(s.pose, s.vel, float(m.value[0]), self.noise_model([self.noise.sigma_mps], m), R_bs)]
