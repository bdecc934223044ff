"""Compass: yaw of the sensor frame. Value: [yaw_rad] in the navigation
frame (ENU: from east, counter-clockwise). A heading from north, clockwise,
converts as yaw = pi/2 - heading."""

from __future__ import annotations

from pydantic import Field

from ..factors.heading import yaw_factor
from ..api import NoiseParams, SensorInfo, SensorPlugin


class CompassNoise(NoiseParams):
    sigma_deg: float = Field(2.0, gt=0)


class CompassSensor(SensorPlugin):
    type_name = "compass"
    info = SensorInfo("unary", "global", ("yaw",), 1)
    Noise = CompassNoise
    value_size = 1

    def factors(self, m, ctx):
        import math
        s = ctx.state(m.t_valid)
        R_bs = self.config.extrinsic.pose3().rotation().matrix()
        return [yaw_factor(s.pose, float(m.value[0]), self.noise_model([math.radians(self.noise.sigma_deg)], m), R_bs)]
