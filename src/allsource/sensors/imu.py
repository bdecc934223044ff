"""IMU: the motion source. Value: [ax, ay, az, gx, gy, gz], specific force
(m/s^2) and angular rate (rad/s) in the IMU frame."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from ..core.process_models import ImuNoise, ImuPreintegrationModel
from .base import NoiseParams, SensorInfo, SensorPlugin


class ImuNoiseParams(NoiseParams):
    accel_noise_density: float = Field(0.01, gt=0, description="m/s^2/sqrt(Hz)")
    gyro_noise_density: float = Field(1e-3, gt=0, description="rad/s/sqrt(Hz)")
    accel_bias_rw: float = Field(1e-3, gt=0, description="m/s^3/sqrt(Hz)")
    gyro_bias_rw: float = Field(1e-5, gt=0, description="rad/s^2/sqrt(Hz)")
    integration_sigma: float = Field(1e-4, gt=0)
    gravity: float = Field(9.81, gt=0)
    max_gap_s: float = Field(0.1, gt=0, description="holes longer than this are bridged by constant velocity")
    # measuring ranges: a sample beyond them is corrupt (a MEMS IMU saturates at 16 g / 2000 deg/s)
    accel_range_mps2: float = Field(160.0, gt=0, description="largest specific force per axis")
    gyro_range_radps: float = Field(35.0, gt=0, description="largest angular rate per axis")


class ImuSensor(SensorPlugin):
    type_name = "imu"
    info = SensorInfo("motion", "differential", ("rotation", "acceleration"), 6)
    Noise = ImuNoiseParams
    value_size = 6

    def __init__(self, config, rig):
        super().__init__(config, rig)
        n = self.noise
        self._model = ImuPreintegrationModel(
            ImuNoise(n.accel_noise_density, n.gyro_noise_density, n.accel_bias_rw, n.gyro_bias_rw,
                     n.integration_sigma, n.gravity, n.max_gap_s),
            body_P_sensor=config.extrinsic.pose3())

    def motion_model(self):
        return self._model

    def check(self, m):
        n = self.noise
        if np.max(np.abs(m.value[:3])) > n.accel_range_mps2:
            return "specific force beyond the IMU's range (accel_range_mps2)"
        if np.max(np.abs(m.value[3:])) > n.gyro_range_radps:
            return "angular rate beyond the IMU's range (gyro_range_radps)"
        return None

    def ingest(self, m) -> None:
        self._model.add_sample(m.t_valid, m.value[:3], m.value[3:])
