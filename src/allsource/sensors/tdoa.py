"""TDOA: time difference of arrival of a signal from a pair of beacons at
known positions, given as a range difference. One reading per pair:
    value = [range_diff_m, b1_e, b1_n, b1_u, b2_e, b2_n, b2_u]
range_diff_m = c * (t_arrival_from_b1 - t_arrival_from_b2) = |b1 - p| - |b2 - p|
(m), beacon positions in the navigation frame (m), p the receiver antenna
(body origin + extrinsic translation). The beacons are taken as exact; a
reading's covariance (7x7) contributes only its [0, 0] entry.

Simulated: beacons as for ranging (sim.truth.beacons, max_range_m), every
beacon paired with the first; sim.truth outlier_rate / outlier_m [lo, hi]
offsets exactly that fraction of the readings by lo..hi, of random sign."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from ..factors.tdoa import tdoa_factor
from ..api import NoiseParams, SensorInfo, SensorPlugin
from ..sim_api import beacons, emit, sample_times, scalar_outliers


class TdoaNoise(NoiseParams):
    sigma_m: float = Field(1.0, gt=0, description="range-difference noise, m")


class TdoaSensor(SensorPlugin):
    type_name = "tdoa"
    info = SensorInfo("unary", "global", ("position",), 3)
    Noise = TdoaNoise
    value_size = 7
    template_rate_hz = 1.0

    def check(self, m):
        b1, b2 = m.value[1:4], m.value[4:7]
        base = np.linalg.norm(b1 - b2)
        if base < 1e-3:
            return "the two beacons coincide"
        if abs(m.value[0]) > base + 1e-6 + 10 * self.noise.sigma_m:
            return f"range difference {m.value[0]:.1f} m exceeds the baseline {base:.1f} m"
        return None

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        c = m.covariance_matrix()
        sig = float(np.sqrt(c[0, 0])) if c is not None else self.noise.sigma_m
        arm = np.asarray(self.config.extrinsic.translation, float)
        return [tdoa_factor(s.pose, m.value[1:4], m.value[4:7], float(m.value[0]), arm,
                            self.noise_model([sig]))]

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        bs = beacons(sim)
        if len(bs) < 2:
            raise ValueError(f"TDOA sensor {cfg.id!r}: needs at least two beacons")
        max_r = float(sim.truth.get("max_range_m", 5000.0))
        arm = np.asarray(cfg.extrinsic.translation, float)
        ts, vals = [], []
        for ti in sample_times(truth, cfg, sim):
            R, p, _ = truth.at(ti)
            pa = p + R @ arm
            r = np.linalg.norm(bs - pa, axis=1)
            if r[0] > max_r:
                continue
            for k in range(1, len(bs)):
                if r[k] <= max_r:
                    ts.append(ti)
                    vals.append(np.r_[r[0] - r[k] + rng.normal(0, n.sigma_m), bs[0], bs[k]])
        vals = np.asarray(vals).reshape(-1, 7)
        vals[:, 0] += scalar_outliers(len(vals), sim, rng, positive=False)
        return emit(cfg, sim, rng, np.asarray(ts), vals)
