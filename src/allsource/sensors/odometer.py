"""Odometer: forward speed along the sensor's x axis. Value: [speed_mps]."""

from __future__ import annotations

from pydantic import Field

from ..factors.speed import speed_factor
from ..api import NoiseParams, SensorInfo, SensorPlugin


class OdometerNoise(NoiseParams):
    sigma_mps: float = Field(0.1, gt=0)
    max_speed_mps: float = Field(150.0, gt=0, description="faster readings are refused (wrong units?)")


class OdometerSensor(SensorPlugin):
    type_name = "odometer"
    info = SensorInfo("unary", "differential", ("speed",), 1)
    Noise = OdometerNoise
    value_size = 1

    def check(self, m):
        if abs(m.value[0]) > self.noise.max_speed_mps:
            return f"speed {m.value[0]:.4g} m/s beyond max_speed_mps (wrong units?)"
        return None

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        R_bs = self.config.extrinsic.pose3().rotation().matrix()
        return [speed_factor(s.pose, s.vel, float(m.value[0]), self.noise_model([self.noise.sigma_mps], m), R_bs)]
