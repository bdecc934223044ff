"""2D lidar (scan matching): relative pose in the ground plane between two
states. Binary:
    value = [t_prev, dx_m, dy_m, dyaw_rad]
t_prev is the time of the earlier scan (the reading's t_valid the later);
(dx, dy) is the sensor's horizontal displacement expressed in the earlier
scan's heading frame (x along the sensor's x axis projected on the ground,
y to its left), dyaw the change of the sensor's yaw. It constrains x, y and
yaw only; altitude, roll and pitch are left to the other sensors (custom
SE(2)-in-SE(3) factor, factors/planar.py). A reading's 4x4 covariance, when
given, supplies the 3x3 block of (dx, dy, dyaw).

From a bag: the relative pose between consecutive messages of an Odometry,
PoseStamped or PoseWithCovarianceStamped (the first is refused, counted).
Simulated: scan-to-scan planar motion of the sensor plus white noise, one
reading per pair of consecutive scans (none across a dropout longer than 1.5
periods)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydantic import Field

from ..factors.planar import planar_between_factor
from ..api import NoiseParams, RosMapping, SensorInfo, SensorPlugin
from ..sim_api import emit, sample_times, sensor_pose
from . import ros_msgs


class Lidar2dNoise(NoiseParams):
    sigma_xy_m: float = Field(0.05, gt=0, description="per-scan-pair translation noise, m")
    sigma_yaw_deg: float = Field(0.1, gt=0, description="per-scan-pair yaw noise, deg")
    max_speed_mps: float = Field(100.0, gt=0, description="a scan pair implying a faster motion is rejected "
                                 "(a failed scan match)")


def _from_ros(msgtype, msg, t, ctx):
    pos, q, _ = ros_msgs.pose_of(msg, msgtype)
    cur = (t, pos.x, pos.y, ros_msgs.yaw_of(q))
    prev = ctx.memory.get("pose")
    ctx.memory["pose"] = cur
    if prev is None:
        return "first pose (no relative pose yet)"
    if not cur[0] > prev[0]:
        return "pose stamp not after the previous one"
    c, s = math.cos(prev[3]), math.sin(prev[3])
    dx, dy = cur[1] - prev[1], cur[2] - prev[2]
    dyaw = math.atan2(math.sin(cur[3] - prev[3]), math.cos(cur[3] - prev[3]))
    return [prev[0], c * dx + s * dy, -s * dx + c * dy, dyaw], None


def _planar_state(truth, cfg, t):
    _, _, _, Rs, ps = sensor_pose(truth, cfg, t)
    return ps[:2], math.atan2(Rs[1, 0], Rs[0, 0])


class Lidar2dSensor(SensorPlugin):
    type_name = "lidar2d"
    info = SensorInfo("binary", "differential", ("yaw", "position"), 3)
    Noise = Lidar2dNoise
    value_size = 4
    template_rate_hz = 1.0
    ros = RosMapping(ros_msgs.POSES, _from_ros)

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

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        t = sample_times(truth, cfg, sim)
        ts, vals = [], []
        for a, b in zip(t[:-1], t[1:]):
            if b - a > 1.5 / cfg.rate_hz:
                continue
            xa, ya = _planar_state(truth, cfg, a)
            xb, yb = _planar_state(truth, cfg, b)
            c, s = math.cos(ya), math.sin(ya)
            d = np.array([[c, s], [-s, c]]) @ (xb - xa)
            dyaw = (yb - ya + math.pi) % (2 * math.pi) - math.pi
            ts.append(b)
            vals.append([a, *(d + rng.normal(0, n.sigma_xy_m, 2)),
                         dyaw + rng.normal(0, math.radians(n.sigma_yaw_deg))])
        return emit(cfg, sim, rng, np.asarray(ts), np.asarray(vals).reshape(-1, 4))
