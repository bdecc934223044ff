"""Constant-velocity motion model: the core's default when no sensor
provides one (no IMU), and a motion source's bridge over a hole in its data.

White-noise acceleration and a rotation random walk between any two state
times. Bridging for another model, it carries that model's declared
variables across the hole with the factor each declares (`between`).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from ..api import StateKeys, StateVariable
from ..factors.motion import constant_velocity_factor, cv_noise


@dataclass
class _Segment:
    factors: list
    dt: float

    def predict(self, pose, vel, own):
        return ConstantVelocityModel.extrapolate(pose, vel, self.dt)


class ConstantVelocityModel:
    def __init__(self, accel_density: float, rot_density_rad: float, carried: tuple[StateVariable, ...] = (),
                 up_accel_density: float | None = None):
        """`up_accel_density`: the up axis's own (a ground vehicle's), None: `accel_density`."""
        self.accel_density = accel_density if up_accel_density is None else (
            np.array([accel_density, accel_density, up_accel_density]))
        self.rot_density = rot_density_rad
        # the variables of the model it bridges for (the states carry them)
        self.variables = tuple(carried)

    def factors(self, a: StateKeys, b: StateKeys) -> list:
        dt = b.t - a.t
        fs = [constant_velocity_factor(a.pose, a.vel, b.pose, b.vel, dt, self.accel_density, self.rot_density)]
        fs += [var.between(ka, kb, dt) for var, ka, kb in zip(self.variables, a.motion, b.motion)]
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

    def propagate(self, pose, vel, own, ta: float, tb: float):
        dt = max(tb - ta, 0.0)
        p, v = self.extrapolate(pose, vel, dt)
        F = np.eye(9)
        F[3:6, 6:9] = dt * np.eye(3)
        Q = cv_noise(max(dt, 1e-9), self.accel_density, self.rot_density).covariance()
        return p, v, F, Q
