"""Planar twist odometer: the most common ground-robot sensor. Value:
    [vx_mps, vy_mps, wz_radps]
body-frame velocity in the ground plane and turn rate, as a wheel odometer or
a ROS `Odometry` twist gives them. Each reading and the one before it of this
sensor make a relative pose between their two states, integrated over the
interval with the later reading's twist held constant:
- `integration: exp` (default): the exact arc of a constant twist (Pose2 exponential);
- `integration: earlier_frame`: dx = vx dt, dy = vy dt in the earlier state's
  heading frame, dyaw = wz dt (how some data sets, e.g. libRSF's M3500, build it).
The factor is GTSAM's BetweenFactorPose3 (C++, no Python callback): x, y and yaw
from the twist's noise times dt, and the motion out of the ground plane (z,
roll, pitch) held tight per step, so a robot with no IMU stays on
its plane (`planar_sigma_m`, `planar_sigma_rad`). A reading's covariance (3x3, diagonal or one variance) is of
(vx, vy, wz); its diagonal is used.

From a bag: the twist of an Odometry (its covariance's vx, vy, wz diagonal) or
a TwistStamped. Simulated: the mean twist over each interval, as wheel
odometry reports it (the log of the ground-plane relative pose from the
previous reading, over dt), plus white noise."""

from __future__ import annotations

import math
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..api import SIGMA_FLOOR_RATIO, NoiseParams, Reject, RosMapping, SensorInfo, SensorPlugin
from ..noise.robust import apply_robust
from ..sim_api import emit, sample_times
from . import ros_msgs


class PlanarOdometerNoise(NoiseParams):
    sigma_v_mps: float = Field(0.05, gt=0, description="velocity noise per axis, m/s")
    sigma_wz_radps: float = Field(0.01, gt=0, description="turn-rate noise, rad/s")
    # tight on the tilt: nothing else holds roll and pitch without an IMU, and a tilt random
    # walk turns distance into height (0.01 rad a step: 33 m of height error over 780 m)
    planar_sigma_m: float = Field(0.01, gt=0, description="height change allowed per step, m")
    planar_sigma_rad: float = Field(1e-4, gt=0, description="roll and pitch change allowed per step, rad")
    max_speed_mps: float = Field(50.0, gt=0, description="faster readings are refused (wrong units?)")
    max_rate_radps: float = Field(10.0, gt=0, description="faster turns are refused (deg/s given as rad/s?)")
    max_step_s: float = Field(2.0, gt=0, description="readings farther apart than this are not integrated")


class PlanarOdometerParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    integration: Literal["exp", "earlier_frame"] = Field(
        "exp", description="exp: the exact arc of a constant twist; earlier_frame: dx = vx dt, dy = vy dt")


def _from_ros(msgtype, msg, t, ctx):
    tw, c6 = ros_msgs.twist_of(msg, msgtype)
    cov = None
    if c6 is not None:
        d = np.array([c6[0, 0], c6[1, 1], c6[5, 5]])
        cov = np.diag(d) if np.all(d > 0) else None
    return [tw.linear.x, tw.linear.y, tw.angular.z], cov


class PlanarOdometerSensor(SensorPlugin):
    type_name = "planar_odometer"
    info = SensorInfo("binary", "differential", ("speed", "yaw"), 3)
    Noise = PlanarOdometerNoise
    Params = PlanarOdometerParams
    value_size = 3
    template_rate_hz = 1.0
    ros = RosMapping(ros_msgs.TWISTS, _from_ros, suggested=ros_msgs.TWISTS)

    def __init__(self, config, rig):
        super().__init__(config, rig)
        self._times: list[float] = []   # valid times of the readings taken, in order

    def check(self, m):
        vx, vy, wz = (float(x) for x in m.value)
        if math.hypot(vx, vy) > self.noise.max_speed_mps:
            return f"speed {math.hypot(vx, vy):.4g} m/s beyond max_speed_mps (wrong units?)"
        if abs(wz) > self.noise.max_rate_radps:
            return f"turn rate {wz:.4g} rad/s beyond max_rate_radps (deg/s?)"
        return None

    def _prev(self, t: float) -> float | None:
        earlier = [x for x in self._times[-8:] if x < t]
        return max(earlier) if earlier else None

    def times(self, m):
        p = self._prev(m.t_valid)
        return (m.t_valid,) if p is None else (p, m.t_valid)

    def factors(self, m, ctx):
        t = m.t_valid
        tp = self._prev(t)
        self._times.append(t)
        self._times.sort()
        del self._times[:-16]
        if tp is None:
            return []   # the first reading: nothing to integrate yet
        dt = t - tp
        if dt > self.noise.max_step_s:
            return []   # a gap: the motion between is not known
        si, sj = ctx.state(tp), ctx.state(t)
        if si.index == sj.index:
            return []
        vx, vy, wz = (float(x) for x in m.value)
        if self.params.integration == "exp":
            d = gtsam.Pose2.Expmap(np.array([vx * dt, vy * dt, wz * dt]))
            dx, dy, dyaw = d.x(), d.y(), d.theta()
        else:
            dx, dy, dyaw = vx * dt, vy * dt, wz * dt
        n = self.noise
        sv = np.array([n.sigma_v_mps, n.sigma_v_mps, n.sigma_wz_radps])
        C = m.covariance_matrix()
        if C is not None:
            own = np.sqrt(np.maximum(np.diag(C), 0.0))
            if np.any(own < SIGMA_FLOOR_RATIO * sv):
                raise Reject("covariance far below the sensor's noise (a variance given as a sigma? "
                             "wrong units?)", f"sigmas {np.round(own, 6)} against the rig's {sv}")
            sv = own
        pr, pz = n.planar_sigma_rad, n.planar_sigma_m
        model = apply_robust(gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[pr, pr, sv[2] * dt, sv[0] * dt, sv[1] * dt, pz]), self.config.robust)
        rel = gtsam.Pose3(gtsam.Rot3.Rz(dyaw), np.array([dx, dy, 0.0]))
        return [gtsam.BetweenFactorPose3(si.pose, sj.pose, rel, model)]

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        t = sample_times(truth, cfg, sim)
        vals, prev = [], None

        def pose2(ti):
            R, p, _ = truth.at(ti)
            return gtsam.Pose2(p[0], p[1], math.atan2(R[1, 0], R[0, 0]))
        for ti in t:
            tp = prev if prev is not None else ti - 1.0 / cfg.rate_hz
            dt = ti - tp
            xi = gtsam.Pose2.Logmap(pose2(tp).between(pose2(ti))) / dt
            vals.append([xi[0] + rng.normal(0, n.sigma_v_mps), xi[1] + rng.normal(0, n.sigma_v_mps),
                         xi[2] + rng.normal(0, n.sigma_wz_radps)])
            prev = ti
        return emit(cfg, sim, rng, t, vals)
