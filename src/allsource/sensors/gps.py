"""GPS position fix. Value: [e, n, u], the antenna position in the navigation
frame (m), or with `params: {frame: geodetic}` [latitude_deg, longitude_deg,
altitude_m] (WGS-84), converted to ENU at `rig.origin` (pymap3d), the way
robot_localization's navsat_transform does. Without an origin the first fix
sets it (logged), so the rig's initial position should then be [0, 0, 0]. A
reading's covariance is in ENU metres either way (as a ROS NavSatFix's)."""

from __future__ import annotations

import logging
from typing import Literal

import gtsam
import numpy as np
import pymap3d
from pydantic import BaseModel, ConfigDict, Field

from ..api import NoiseParams, SensorInfo, SensorPlugin

log = logging.getLogger(__name__)


class GpsNoise(NoiseParams):
    sigma_h: float = Field(2.0, gt=0, description="horizontal sigma, m")
    sigma_v: float | None = Field(None, gt=0, description="vertical sigma, m (default: sigma_h)")


class GpsParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    frame: Literal["enu", "geodetic"] = Field("enu", description="enu: [e, n, u] metres in the navigation "
                                              "frame; geodetic: [lat_deg, lon_deg, alt_m], converted at rig.origin")


class GpsSensor(SensorPlugin):
    type_name = "gps"
    info = SensorInfo("unary", "global", ("position",), 3)
    Noise = GpsNoise
    Params = GpsParams
    value_size = 3

    def __init__(self, config, rig):
        super().__init__(config, rig)
        o = rig.origin
        self._origin = None if o is None else (o.lat_deg, o.lon_deg, o.alt_m)

    def _enu(self, m) -> np.ndarray:
        if self.params.frame == "enu":
            return m.value
        lat, lon, alt = (float(x) for x in m.value)
        if self._origin is None:
            self._origin = (lat, lon, alt)
            log.warning("%s: no rig.origin; the first fix (%.7f, %.7f, %.2f) sets it", self.id, lat, lon, alt)
        return np.array(pymap3d.geodetic2enu(lat, lon, alt, *self._origin), float)

    def check(self, m):
        if self.params.frame == "geodetic":
            lat, lon = float(m.value[0]), float(m.value[1])
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 360.0):
                return f"latitude {lat:.4g} / longitude {lon:.4g} out of range (ENU metres given as geodetic?)"
        d = float(np.linalg.norm(self._enu(m)))
        if d > self.rig.estimator.max_distance_m:
            hint = " (ECEF coordinates given as ENU?)" if 6.2e6 < d < 6.5e6 else ""
            return f"position {d:.4g} m from the rig origin, beyond max_distance_m{hint}"
        return None

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        n = self.noise
        sig = [n.sigma_h, n.sigma_h, n.sigma_v or n.sigma_h]
        arm = np.asarray(self.config.extrinsic.translation, float)
        model = self.noise_model(sig, m)
        z = self._enu(m)
        if np.any(arm != 0):
            return [gtsam.GPSFactorArm(s.pose, z, arm, model)]
        return [gtsam.GPSFactor(s.pose, z, model)]
