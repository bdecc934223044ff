"""Inclinometer: roll and pitch of the sensor frame. Value: [roll_rad, pitch_rad],
the roll and pitch of the sensor frame in the navigation frame (ZYX Euler
angles, R = Rz(yaw) Ry(pitch) Rx(roll), ENU). Equivalent to the direction of
"up" in the sensor frame, s_up = R^T e_z = (-sin p, sin r cos p, cos r cos p):
GTSAM's AttitudeFactorPose3 with nRef = e_z and bMeasured = R_bs s_up. It
observes roll and pitch, never yaw. The model is the attitude itself
(accelerations of the vehicle are not simulated into it). A reading's 2x2
covariance is applied as an isotropic sigma from its largest diagonal entry
(the factor's 2 error axes are the Unit3 tangent basis, not roll and pitch).
Simulated: the true roll and pitch of the sensor frame plus white noise."""

from __future__ import annotations

import math

import gtsam
import numpy as np
from pydantic import Field

from ..api import NoiseParams, SensorInfo, SensorPlugin
from ..sim_api import emit, sample_times, sensor_pose


class InclinometerNoise(NoiseParams):
    sigma_deg: float = Field(0.1, gt=0, description="roll and pitch noise, deg")


def up_in_sensor(roll: float, pitch: float) -> np.ndarray:
    cp = math.cos(pitch)
    return np.array([-math.sin(pitch), math.sin(roll) * cp, math.cos(roll) * cp])


class InclinometerSensor(SensorPlugin):
    type_name = "inclinometer"
    info = SensorInfo("unary", "global", ("roll", "pitch"), 2)
    Noise = InclinometerNoise
    value_size = 2
    template_rate_hz = 1.0

    def __init__(self, config, rig):
        super().__init__(config, rig)
        self._R_bs = config.extrinsic.pose3().rotation().matrix()

    def check(self, m):
        r, p = m.value
        if abs(r) > math.pi or abs(p) > math.pi / 2:
            return f"roll {r:.3f} / pitch {p:.3f} rad out of range"
        return None

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        c = m.covariance_matrix()
        sig = float(np.sqrt(np.max(np.diag(c)))) if c is not None else math.radians(self.noise.sigma_deg)
        b_up = self._R_bs @ up_in_sensor(float(m.value[0]), float(m.value[1]))
        return [gtsam.AttitudeFactorPose3(s.pose, gtsam.Unit3(np.array([0.0, 0.0, 1.0])),
                                          self.noise_model([sig, sig]), gtsam.Unit3(b_up))]

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        ts = sample_times(truth, cfg, sim)
        vals = []
        for ti in ts:
            ypr = gtsam.Rot3(sensor_pose(truth, cfg, ti)[3]).ypr()
            vals.append([ypr[2] + rng.normal(0, math.radians(n.sigma_deg)),
                         ypr[1] + rng.normal(0, math.radians(n.sigma_deg))])
        return emit(cfg, sim, rng, ts, np.asarray(vals).reshape(-1, 2))
