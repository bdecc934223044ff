"""Ranging device: range to a beacon at a known position. One reading per beacon:
    value = [range_m, beacon_e, beacon_n, beacon_u]
range (m) from the sensor (body pose composed with the extrinsic) to the
beacon, whose position (navigation frame, m) comes in the reading.

GTSAM's RangeFactor3D / RangeFactorWithTransform3D (Pose3 to Point3): each
beacon is a variable owned by this plugin, made once per beacon position and
pinned by a tight prior (`beacon_sigma_m`), since GTSAM's range factors take
both ends as variables. A reading's covariance (4x4) contributes only its
[0, 0] entry.

From a bag: a Range, with the beacon's position from the topic's entry
(`beacon: [x, y, z]`); a range outside [min_range, max_range] is refused,
counted. Simulated: beacons at sim.truth.beacons (default four at the corners
of a 1 km square around the origin, 20 m up), within sim.truth.max_range_m
(5 km); sim.truth outlier_rate / outlier_m [lo, hi] gives exactly that
fraction of the readings a positive NLOS delay lo..hi."""

from __future__ import annotations

import math

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..api import NoiseParams, RosMapping, SensorInfo, SensorPlugin
from ..sim_api import beacons, emit, sample_times, scalar_outliers, sensor_pose
from . import ros_msgs
from ..factors.mixture_range import mixture_range_factor
from ..noise.scalar_mixture import parse_mixture


class RangingNoise(NoiseParams):
    sigma_m: float = Field(0.5, gt=0, description="range noise, m")
    beacon_sigma_m: float = Field(1e-3, gt=0, description="prior sigma of a beacon position, m")


class RangingRosOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    beacon: tuple[float, float, float] | None = Field(None, description="the beacon's position, m")


def _from_ros(msgtype, msg, t, ctx):
    r = float(msg.range)
    if not (msg.min_range <= r <= msg.max_range) or not math.isfinite(r):
        return "range outside [min_range, max_range]"
    if ctx.options.beacon is None:
        return "ranging needs `beacon: [x, y, z]` in the mapping"
    return [r, *ctx.options.beacon], None


class RangingSensor(SensorPlugin):
    noise_mixture = False
    noise_mixture_note = "use params.mixture: a range mixture in metres"
    type_name = "ranging"
    info = SensorInfo("unary", "global", ("position",), 3)
    Noise = RangingNoise
    value_size = 4
    template_rate_hz = 1.0
    ros = RosMapping((ros_msgs.RANGE,), _from_ros, suggested=(ros_msgs.RANGE,), options=RangingRosOptions,
                     template_keys="beacon: [0.0, 0.0, 0.0]")

    def __init__(self, config, rig):
        super().__init__(config, rig)
        self._T_bs = config.extrinsic.pose3()
        self._plain = np.allclose(config.extrinsic.translation, 0) and np.allclose(config.extrinsic.rpy_deg, 0)
        self._beacons: dict[tuple, int] = {}
        self.adaptive = parse_mixture(config.params)

    def check(self, m):
        if not 0.0 <= m.value[0] < 1e7:
            return f"range {m.value[0]:.1f} m out of range"
        return None

    def _beacon_key(self, b: np.ndarray, ctx, out: list) -> int:
        tag = tuple(np.round(b, 3))
        k = self._beacons.get(tag)
        if k is None:
            k = self._beacons[tag] = ctx.new_key(3, persistent=True, gauge="point")
            ctx.insert_value(k, np.asarray(b, float))
            out.append(gtsam.PriorFactorPoint3(k, np.asarray(b, float),
                                               gtsam.noiseModel.Isotropic.Sigma(3, self.noise.beacon_sigma_m)))
        return k

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        out: list = []
        kb = self._beacon_key(m.value[1:4], ctx, out)
        c = m.covariance_matrix()
        sig = float(np.sqrt(c[0, 0])) if c is not None else self.noise.sigma_m
        noise = self.noise_model([sig])
        r = float(m.value[0])
        if self.adaptive is not None:
            self.adaptive.hold(s, r, np.asarray(m.value[1:4], float))
            out.append(mixture_range_factor(s.pose, kb, r, np.asarray(self.config.extrinsic.translation, float),
                                            self.adaptive.mixture))
            return out
        if self._plain:
            out.append(gtsam.RangeFactor3D(s.pose, kb, r, noise))
        else:
            out.append(gtsam.RangeFactorWithTransform3D(s.pose, kb, r, noise, self._T_bs))
        return out

    def before_update(self, ctx, horizon: float) -> None:
        """Residuals of the readings whose states are solved; refit the mixture every so often."""
        if self.adaptive is None:
            return
        arm = np.asarray(self.config.extrinsic.translation, float)
        self.adaptive.learn(ctx, lambda est, r, b: r - float(np.linalg.norm(est[0].transformFrom(arm) - b)))

    @property
    def mixture(self):
        return None if self.adaptive is None else self.adaptive.mixture

    @property
    def refits(self) -> int:
        return 0 if self.adaptive is None else self.adaptive.refits

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        bs = beacons(sim)
        max_r = float(sim.truth.get("max_range_m", 5000.0))
        ts, vals = [], []
        for ti in sample_times(truth, cfg, sim):
            ps = sensor_pose(truth, cfg, ti)[4]
            for b in bs:
                r = np.linalg.norm(b - ps)
                if r <= max_r:
                    ts.append(ti)
                    vals.append(np.r_[r + rng.normal(0, n.sigma_m), b])
        vals = np.asarray(vals).reshape(-1, 4)
        vals[:, 0] += scalar_outliers(len(vals), sim, rng)
        return emit(cfg, sim, rng, np.asarray(ts), vals)
