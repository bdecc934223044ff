"""Compass: yaw of the sensor frame. Value: [yaw_rad] in the navigation
frame (ENU: from east, counter-clockwise). A heading from north, clockwise,
converts as yaw = pi/2 - heading.

From a bag: a MagneticField, assuming a level sensor (yaw = 90 deg -
declination - atan2(By, Bx), `declination_deg` in the topic's entry), or the
yaw of an Odometry, PoseStamped or PoseWithCovarianceStamped."""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..factors.heading import yaw_factor
from ..api import NoiseParams, RosMapping, SensorInfo, SensorPlugin
from ..sim_api import emit, sample_times
from . import ros_msgs


class CompassNoise(NoiseParams):
    sigma_deg: float = Field(2.0, gt=0, description="sigma of the heading, deg")


class CompassRosOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    declination_deg: float = Field(0.0, description="magnetic declination (east positive), deg")


def _from_ros(msgtype, msg, t, ctx):
    if msgtype == ros_msgs.MAGNETIC_FIELD:
        f = msg.magnetic_field
        if math.hypot(f.x, f.y) <= 0:
            return "no horizontal field"
        yaw = math.radians(90.0 - ctx.options.declination_deg) - math.atan2(f.y, f.x)
        return [math.atan2(math.sin(yaw), math.cos(yaw))], None
    _, q, cov6 = ros_msgs.pose_of(msg, msgtype)
    cov = None
    if cov6 is not None and cov6[5, 5] > 0:
        cov = np.array([[cov6[5, 5]]])
    return [ros_msgs.yaw_of(q)], cov


class CompassSensor(SensorPlugin):
    type_name = "compass"
    info = SensorInfo("unary", "global", ("yaw",), 1)
    Noise = CompassNoise
    value_size = 1
    template_rate_hz = 1.0
    ros = RosMapping((ros_msgs.MAGNETIC_FIELD, *ros_msgs.POSES), _from_ros,
                     suggested=(ros_msgs.MAGNETIC_FIELD,), options=CompassRosOptions)

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        R_bs = self.config.extrinsic.pose3().rotation().matrix()
        return [yaw_factor(s.pose, float(m.value[0]), self.noise_model([math.radians(self.noise.sigma_deg)], m), R_bs)]

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        t = sample_times(truth, cfg, sim)
        R_bs = cfg.extrinsic.pose3().rotation().matrix()
        vals = []
        for ti in t:
            c = truth.at(ti)[0] @ R_bs[:, 0]
            y = np.arctan2(c[1], c[0]) + rng.normal(0, np.radians(n.sigma_deg))
            vals.append([(y + np.pi) % (2 * np.pi) - np.pi])
        return emit(cfg, sim, rng, t, vals)
