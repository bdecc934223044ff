"""Odometer: forward speed along the sensor's x axis. Value: [speed_mps].
From a bag: twist.linear.x of an Odometry or TwistStamped. Simulated: the true
forward speed times (1 + sim.truth scale_error), plus white noise."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from ..factors.speed import speed_factor
from ..api import NoiseParams, RosMapping, SensorInfo, SensorPlugin
from ..sim_api import emit, sample_times
from . import ros_msgs


class OdometerNoise(NoiseParams):
    sigma_mps: float = Field(0.1, gt=0, description="sigma of the forward speed, m/s")
    max_speed_mps: float = Field(150.0, gt=0, description="faster readings are refused (wrong units?)")


def _from_ros(msgtype, msg, t, ctx):
    tw, c6 = ros_msgs.twist_of(msg, msgtype)
    cov = None
    if c6 is not None:
        c = float(c6[0, 0])
        cov = np.array([[c]]) if c > 0 else None
    return [tw.linear.x], cov


class OdometerSensor(SensorPlugin):
    type_name = "odometer"
    info = SensorInfo("unary", "differential", ("speed",), 1)
    Noise = OdometerNoise
    value_size = 1
    template_rate_hz = 10.0
    ros = RosMapping(ros_msgs.TWISTS, _from_ros)

    def check(self, m):
        if abs(m.value[0]) > self.noise.max_speed_mps:
            return f"speed {m.value[0]:.4g} m/s beyond max_speed_mps (wrong units?)"
        return None

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        R_bs = self.config.extrinsic.pose3().rotation().matrix()
        return [speed_factor(s.pose, s.vel, float(m.value[0]), self.noise_model([self.noise.sigma_mps], m), R_bs)]

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        t = sample_times(truth, cfg, sim)
        R_bs = cfg.extrinsic.pose3().rotation().matrix()
        scale = 1.0 + float(sim.truth.get("scale_error", 0.0))
        vals = []
        for ti in t:
            R, _, v = truth.at(ti)
            vals.append([scale * (R_bs[:, 0] @ (R.T @ v)) + rng.normal(0, n.sigma_mps)])
        return emit(cfg, sim, rng, t, vals)
