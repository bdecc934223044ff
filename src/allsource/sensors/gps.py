"""GPS position fix. Value: [e, n, u], the antenna position in the navigation
frame (m), or with `params: {frame: geodetic}` [latitude_deg, longitude_deg,
altitude_m] (WGS-84), converted to ENU at `rig.origin` (pymap3d), the way
robot_localization's navsat_transform does. Without an origin the first fix
sets it (logged), so the rig's initial position should then be [0, 0, 0]. A
reading's covariance is in ENU metres either way (as a ROS NavSatFix's).

From a bag: a NavSatFix (ENU at the mapping's origin, pymap3d; a fix with
status < 0 or NaN is refused, a known position_covariance is the reading's),
or the position of an Odometry, PoseStamped or PoseWithCovarianceStamped
(the pose covariance's position block).

Simulated: the antenna position plus white noise; sim.truth outlier_rate /
outlier_m [lo, hi] moves that fraction of the fixes (exactly, rounded) lo..hi
metres in a random direction (multipath)."""

from __future__ import annotations

import logging
import math
from typing import Literal

import gtsam
import numpy as np
import pymap3d
from pydantic import BaseModel, ConfigDict, Field

from ..api import NoiseParams, RosMapping, SensorInfo, SensorPlugin
from ..measurement import Measurement
from ..sim_api import emit, pick, sample_times
from . import ros_msgs

log = logging.getLogger(__name__)


class GpsNoise(NoiseParams):
    sigma_h: float = Field(2.0, gt=0, description="horizontal sigma, m")
    sigma_v: float | None = Field(None, gt=0, description="vertical sigma, m (default: sigma_h)")


class GpsParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    frame: Literal["enu", "geodetic"] = Field("enu", description="enu: [e, n, u] metres in the navigation "
                                              "frame; geodetic: [lat_deg, lon_deg, alt_m], converted at rig.origin")


def _from_ros(msgtype, msg, t, ctx):
    if msgtype == ros_msgs.NAV_SAT_FIX:
        if msg.status.status < 0:
            return "no fix (status < 0)"
        lla = (msg.latitude, msg.longitude, msg.altitude)
        if not all(math.isfinite(v) for v in lla):
            return "non-finite fix"
        cov = None
        if msg.position_covariance_type > 0:
            cov = np.asarray(msg.position_covariance, float).reshape(3, 3)
        return list(ctx.local(*lla)), cov
    pos, _, cov6 = ros_msgs.pose_of(msg, msgtype)
    return [pos.x, pos.y, pos.z], ros_msgs.position_cov(cov6)


def add_position_outliers(measurements: list[Measurement], sensor_id: str, rate: float,
                          lo: float, hi: float, rng: np.random.Generator) -> tuple[list[Measurement], int]:
    """Move round(rate * n) of a position sensor's n readings (value[:3]) lo..hi
    metres in a random direction (e.g. GPS multipath). Returns the new list
    and the number corrupted."""
    idx = [i for i, m in enumerate(measurements) if m.sensor_id == sensor_id]
    hit = pick(len(idx), rate, rng)
    out = list(measurements)
    for i in np.asarray(idx)[hit]:
        m = out[i]
        d = rng.normal(size=3)
        v = m.value.copy()
        v[:3] += d / np.linalg.norm(d) * rng.uniform(lo, hi)
        out[i] = Measurement(m.sensor_id, m.t_valid, m.t_arrival, v, m.covariance)
    return out, int(hit.sum())


class GpsSensor(SensorPlugin):
    type_name = "gps"
    info = SensorInfo("unary", "global", ("position",), 3)
    Noise = GpsNoise
    Params = GpsParams
    value_size = 3
    one_reading_per_time = True
    template_rate_hz = 1.0
    ros = RosMapping((ros_msgs.NAV_SAT_FIX, *ros_msgs.POSES), _from_ros,
                     suggested=(ros_msgs.NAV_SAT_FIX, ros_msgs.POSE_STAMPED, ros_msgs.POSE_WITH_COVARIANCE),
                     starts_position=True)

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

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        t = sample_times(truth, cfg, sim)
        arm = np.asarray(cfg.extrinsic.translation, float)
        sig = np.array([n.sigma_h, n.sigma_h, n.sigma_v or n.sigma_h])
        vals = []
        for ti in t:
            R, p, _ = truth.at(ti)
            vals.append(p + R @ arm + rng.normal(0, 1, 3) * sig)
        ms = emit(cfg, sim, rng, t, vals)
        rate = float(sim.truth.get("outlier_rate", 0.0))
        if rate > 0:
            lo, hi = sim.truth.get("outlier_m", (50.0, 500.0))
            ms, _ = add_position_outliers(ms, cfg.id, rate, float(lo), float(hi), rng)
        return ms
