"""Constant-velocity motion model: the core's default when no sensor
provides one (no IMU), and the IMU's bridge over a hole in its samples.

White-noise acceleration and a rotation random walk between any two state
times. With `bias_rw` the states carry an IMU bias, held by its random walk
alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from ..api import StateKeys
from ..factors.motion import constant_velocity_factor, cv_noise


@dataclass
class _Segment:
    factors: list
    dt: float

    def predict(self, pose, vel, bias):
        return ConstantVelocityModel.extrapolate(pose, vel, self.dt)


class ConstantVelocityModel:
    def __init__(self, accel_density: float, rot_density_rad: float,
                 bias_rw: tuple[float, float] | None = None):
        self.accel_density = accel_density
        self.rot_density = rot_density_rad
        self.bias_rw = bias_rw            # (accel, gyro) densities when the states carry an IMU bias
        self.has_bias = bias_rw is not None

    def first_state(self, s: StateKeys, initial) -> tuple[list, dict]:
        return [], {}

    def factors(self, a: StateKeys, b: StateKeys) -> list:
        dt = b.t - a.t
        fs = [constant_velocity_factor(a.pose, a.vel, b.pose, b.vel, dt, self.accel_density, self.rot_density)]
        if a.bias is not None and b.bias is not None:
            ra, rg = self.bias_rw or (1e-3, 1e-4)
            s = np.sqrt(max(dt, 1e-6))
            fs.append(gtsam.BetweenFactorConstantBias(
                a.bias, b.bias, gtsam.imuBias.ConstantBias(),
                gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, ra * s), np.full(3, rg * s)])))
        return fs

    def segment(self, a: StateKeys, b: StateKeys, horizon: float, live: bool) -> _Segment:
        return _Segment(self.factors(a, b), b.t - a.t)

    def forget(self, ta: float, tb: float) -> None:
        return None

    def purge(self, t: float) -> None:
        return None

    @staticmethod
    def extrapolate(pose: gtsam.Pose3, vel, dt: float):
        vel = np.asarray(vel, float)
        return gtsam.Pose3(pose.rotation(), pose.translation() + vel * dt), vel

    def propagate(self, pose, vel, bias, ta: float, tb: float):
        dt = max(tb - ta, 0.0)
        p, v = self.extrapolate(pose, vel, dt)
        F = np.eye(9)
        F[3:6, 6:9] = dt * np.eye(3)
        Q = cv_noise(max(dt, 1e-9), self.accel_density, self.rot_density).covariance()
        return p, v, F, Q
