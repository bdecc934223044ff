"""2D lidar (scan matching): relative pose in the ground plane between two
states. Binary:
    value = [t_prev, dx_m, dy_m, dyaw_rad]
t_prev is the time of the earlier scan (the reading's t_valid the later);
(dx, dy) is the sensor's horizontal displacement expressed in the earlier
scan's heading frame (x along the sensor's x axis projected on the ground,
y to its left), dyaw the change of the sensor's yaw. It constrains x, y and
yaw only; altitude, roll and pitch are left to the other sensors (custom
SE(2)-in-SE(3) factor, factors/planar.py). A reading's 4x4 covariance, when
given, supplies the 3x3 block of (dx, dy, dyaw)."""

from __future__ import annotations

import dataclasses
import math

from pydantic import Field

from ..factors.planar import planar_between_factor
from ..api import NoiseParams, SensorInfo, SensorPlugin


class Lidar2dNoise(NoiseParams):
    sigma_xy_m: float = Field(0.05, gt=0, description="per-scan-pair translation noise, m")
    sigma_yaw_deg: float = Field(0.1, gt=0, description="per-scan-pair yaw noise, deg")
    max_speed_mps: float = Field(100.0, gt=0, description="a scan pair implying a faster motion is rejected "
                                 "(a failed scan match)")


class Lidar2dSensor(SensorPlugin):
    type_name = "lidar2d"
    info = SensorInfo("binary", "differential", ("yaw", "position"), 3)
    Noise = Lidar2dNoise
    value_size = 4

    def check(self, m):
        gap = m.t_valid - m.value[0]
        if not gap > 0:
            return "t_prev is not before t_valid"
        if gap > self.rig.estimator.max_delay_s:
            return f"scans {gap:.1f} s apart (more than max_delay_s)"
        if abs(m.value[3]) > math.pi:
            return "dyaw out of (-pi, pi]"
        if math.hypot(m.value[1], m.value[2]) > self.noise.max_speed_mps * gap:
            return "displacement faster than max_speed_mps"
        return None

    def times(self, m):
        return (float(m.value[0]), m.t_valid)

    def factors(self, m, ctx):
        si, sj = ctx.state(float(m.value[0])), ctx.state(m.t_valid)
        if si.index == sj.index:
            return []  # both times fell on one state: nothing to constrain
        n = self.noise
        sig = [n.sigma_xy_m, n.sigma_xy_m, math.radians(n.sigma_yaw_deg)]
        sub = m
        if m.covariance is not None:  # keep (dx, dy, dyaw) only
            sub = dataclasses.replace(m, value=m.value[1:],
                                      covariance=m.covariance_matrix()[1:, 1:].reshape(-1))
        return [planar_between_factor(si.pose, sj.pose, m.value[1:4], self.noise_model(sig, sub),
                                      self.config.extrinsic.pose3())]
