"""Process models: the factors between two arbitrary state times.

The timeline owns the chain of segments and asks a model for the factors of
one segment; splitting a segment is then "remove it, ask for two". The IMU
model keeps every raw sample so any segment can be re-preintegrated.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from ..factors.motion import constant_velocity_factor
from ..sensors.base import StateKeys


@dataclass(frozen=True)
class ImuNoise:
    accel_noise_density: float   # m/s^2/sqrt(Hz)
    gyro_noise_density: float    # rad/s/sqrt(Hz)
    accel_bias_rw: float         # m/s^3/sqrt(Hz)
    gyro_bias_rw: float          # rad/s^2/sqrt(Hz)
    integration_sigma: float = 1e-4
    gravity: float = 9.81
    max_gap_s: float = 0.1       # a longer hole in the samples is not bridged by the IMU


class ImuPreintegrationModel:
    """CombinedImuFactor between two states from the buffered raw samples.

    Preintegration always uses the same bias linearization point (the prior
    bias): the factor of a segment is then a function of the samples alone,
    so the same segment built early or late, in order or after a split, is
    the same factor; GTSAM's first-order bias correction handles the rest.
    """

    def __init__(self, noise: ImuNoise, body_P_sensor: gtsam.Pose3 | None = None,
                 bias0: gtsam.imuBias.ConstantBias | None = None):
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(noise.gravity)
        I3 = np.eye(3)
        p.setAccelerometerCovariance(noise.accel_noise_density ** 2 * I3)
        p.setGyroscopeCovariance(noise.gyro_noise_density ** 2 * I3)
        p.setIntegrationCovariance(noise.integration_sigma ** 2 * I3)
        p.setBiasAccCovariance(noise.accel_bias_rw ** 2 * I3)
        p.setBiasOmegaCovariance(noise.gyro_bias_rw ** 2 * I3)
        if body_P_sensor is not None and not body_P_sensor.equals(gtsam.Pose3(), 1e-12):
            p.setBodyPSensor(body_P_sensor)
        self.params = p
        self.noise = noise
        self.bias0 = bias0 or gtsam.imuBias.ConstantBias()
        self._t = np.empty(0)
        self._acc = np.empty((0, 3))
        self._gyr = np.empty((0, 3))
        self._n = 0
        self._cache: dict[tuple[float, float], gtsam.PreintegratedCombinedMeasurements] = {}

    # --- samples -----------------------------------------------------------
    @property
    def last_time(self) -> float:
        return self._t[self._n - 1] if self._n else -np.inf

    def add_sample(self, t: float, acc, gyr) -> None:
        if self._n and t <= self._t[self._n - 1]:
            raise ValueError(f"IMU sample at {t:.6f} s is not after the previous one "
                             f"({self._t[self._n - 1]:.6f} s)")
        if self._n == len(self._t):  # grow geometrically
            cap = max(1024, 2 * len(self._t))
            self._t = np.resize(self._t, cap)
            self._acc = np.resize(self._acc, (cap, 3))
            self._gyr = np.resize(self._gyr, (cap, 3))
        self._t[self._n] = t
        self._acc[self._n] = acc
        self._gyr[self._n] = gyr
        self._n += 1

    def covers(self, t: float) -> bool:
        return self._n > 0 and self._t[self._n - 1] >= t

    def bridges(self, ta: float, tb: float, tail_ok: bool = False) -> bool:
        """True when the samples span [ta, tb] without a hole over max_gap_s.
        tail_ok: the last sample may end up to max_gap_s before tb (it is held
        to tb), for when no later sample can come any more."""
        if self._n == 0 or self._t[0] > ta + self.noise.max_gap_s:
            return False
        if not self.covers(tb) and not (tail_ok and self._t[self._n - 1] >= tb - self.noise.max_gap_s):
            return False
        i0 = max(int(np.searchsorted(self._t[: self._n], ta, side="right")) - 1, 0)
        i1 = int(np.searchsorted(self._t[: self._n], tb, side="left"))
        ts = self._t[i0: i1 + 1]
        return len(ts) < 2 or float(np.max(np.diff(ts))) <= self.noise.max_gap_s

    # --- factors -----------------------------------------------------------
    def preintegrate(self, ta: float, tb: float) -> gtsam.PreintegratedCombinedMeasurements:
        key = (ta, tb)
        pim = self._cache.get(key)
        if pim is not None:
            return pim
        pim = gtsam.PreintegratedCombinedMeasurements(self.params, self.bias0)
        t = self._t[: self._n]
        k = max(int(np.searchsorted(t, ta, side="right")) - 1, 0)
        # zero-order hold: sample k holds from t[k] until t[k+1]
        while k < self._n and t[k] < tb:
            start = max(t[k], ta)
            end = min(t[k + 1], tb) if k + 1 < self._n else tb
            if end - start > 1e-9:
                pim.integrateMeasurement(self._acc[k], self._gyr[k], end - start)
            k += 1
        self._cache[key] = pim
        return pim

    def factors(self, a: StateKeys, b: StateKeys) -> list:
        pim = self.preintegrate(a.t, b.t)
        return [gtsam.CombinedImuFactor(a.pose, a.vel, b.pose, b.vel, a.bias, b.bias, pim)]

    def predict(self, pose: gtsam.Pose3, vel, bias, ta: float, tb: float):
        nav = self.preintegrate(ta, tb).predict(gtsam.NavState(pose, vel), bias)
        return nav.pose(), nav.velocity()

    def forget(self, ta: float, tb: float) -> None:
        self._cache.pop((ta, tb), None)


class ConstantVelocityModel:
    """Constant velocity, rotation random walk; keeps an IMU bias (if the states
    have one) determined by a bias random walk."""

    def __init__(self, accel_density: float, rot_density_rad: float,
                 bias_rw: tuple[float, float] | None = None):
        self.accel_density = accel_density
        self.rot_density = rot_density_rad
        self.bias_rw = bias_rw  # (accel, gyro) densities when states carry an IMU bias

    def factors(self, a: StateKeys, b: StateKeys) -> list:
        dt = b.t - a.t
        fs = [constant_velocity_factor(a.pose, a.vel, b.pose, b.vel, dt,
                                       self.accel_density, self.rot_density)]
        if a.bias is not None and b.bias is not None:
            ra, rg = self.bias_rw or (1e-3, 1e-4)
            s = np.sqrt(max(dt, 1e-6))
            fs.append(gtsam.BetweenFactorConstantBias(
                a.bias, b.bias, gtsam.imuBias.ConstantBias(),
                gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, ra * s), np.full(3, rg * s)])))
        return fs

    @staticmethod
    def predict(pose: gtsam.Pose3, vel, bias, ta: float, tb: float):
        return gtsam.Pose3(pose.rotation(), pose.translation() + np.asarray(vel) * (tb - ta)), np.asarray(vel)
