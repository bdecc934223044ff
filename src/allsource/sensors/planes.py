"""Laser 3D planes: planes seen by a 3D laser, tracked over time. One reading per plane:
    value = [plane_id, n_x, n_y, n_z, d_m]
the plane n . x + d = 0 in the sensor frame (n a unit normal, d in m; GTSAM's
OrientedPlane3 convention) and an integer id (data association, done by the
front end). Each id is a plane landmark owned by this plugin (an
OrientedPlane3 variable); GTSAM's OrientedPlane3Factor links it to every
state that sees it, which is how planes seen at two states constrain the
relative motion between them.

A landmark is initialised from the first of its observations whose state
is already estimated; observations made before that are held back and added
together then (a plane seen only once adds no information). A reading's 5x5
covariance, when given, supplies sigma of the normal (entry [1, 1], rad^2)
and of the distance ([4, 4], m^2).

Simulated: the facades of the city blocks of the route (sim.truth.block_m,
default 180, street_half_width_m 10), seen within max_range_m (40) from the
street side; vertical planes only, so they say nothing about altitude.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from pydantic import Field

from ..factors.whitened import with_robust
from ..api import NoiseParams, SensorInfo, SensorPlugin
from ..sim_api import emit, sample_times


class PlanesNoise(NoiseParams):
    sigma_normal_deg: float = Field(0.5, gt=0, description="normal direction noise, deg")
    sigma_d_m: float = Field(0.05, gt=0, description="plane distance noise, m")


def _facades_near(p, block, half_w, max_range):
    """(id, unit normal, d) of facades within max_range of p whose outside faces p."""
    out = []
    i0, j0 = int(math.floor(p[0] / block)), int(math.floor(p[1] / block))
    for i in range(i0 - 1, i0 + 2):
        for j in range(j0 - 1, j0 + 2):
            x0, x1 = i * block + half_w, (i + 1) * block - half_w
            y0, y1 = j * block + half_w, (j + 1) * block - half_w
            sides = [(0, np.array([-1.0, 0, 0]), x0, (y0, y1)), (1, np.array([1.0, 0, 0]), x1, (y0, y1)),
                     (2, np.array([0, -1.0, 0]), y0, (x0, x1)), (3, np.array([0, 1.0, 0]), y1, (x0, x1))]
            for k, nrm, c, (lo, hi) in sides:
                ax = 0 if k < 2 else 1
                dist = (p[ax] - c) * nrm[ax]          # distance in front of the facade
                along = p[1 - ax]
                gap = max(lo - along, 0.0, along - hi)
                if dist > 0 and math.hypot(dist, gap) <= max_range:
                    pid = ((i + 1000) * 4000 + (j + 1000)) * 4 + k
                    out.append((pid, nrm, -c * nrm[ax]))  # n . x + d = 0 on the facade
    return out


class PlanesSensor(SensorPlugin):
    type_name = "planes"
    info = SensorInfo("binary", "differential", ("rotation", "position"), 6)  # paper Fig. 2
    Noise = PlanesNoise
    value_size = 5
    template_rate_hz = 1.0

    def __init__(self, config, rig):
        super().__init__(config, rig)
        self._T_sb = config.extrinsic.pose3().inverse()
        self._landmarks: dict[int, int] = {}
        self._waiting: dict[int, list] = {}   # plane id -> [(state, body-frame plane, noise)]

    def check(self, m):
        pid = m.value[0]
        if pid != round(pid) or pid < 0:
            return "plane_id must be a non-negative integer"
        nn = np.linalg.norm(m.value[1:4])
        if not 0.9 < nn < 1.1:
            return f"plane normal of length {nn:.3f} is not a unit vector"
        return None

    def _factor(self, s, z_body: gtsam.OrientedPlane3, gauss, key):
        f = gtsam.OrientedPlane3Factor(z_body.planeCoefficients(), gauss, s.pose, key)
        if self.config.robust is None:
            return f
        return with_robust(f, [6, 3], self.noise_model(np.ones(3)))

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        pid = int(round(m.value[0]))
        z = gtsam.OrientedPlane3(gtsam.Unit3(m.value[1:4] / np.linalg.norm(m.value[1:4])), float(m.value[4]))
        z_body = z.transform(self._T_sb)
        c = m.covariance_matrix()
        if c is not None:
            sig = [math.sqrt(c[1, 1])] * 2 + [math.sqrt(c[4, 4])]
        else:
            sig = [math.radians(self.noise.sigma_normal_deg)] * 2 + [self.noise.sigma_d_m]
        gauss = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sig))
        key = self._landmarks.get(pid)
        if key is not None:
            return [self._factor(s, z_body, gauss, key)]
        self._forget_old(m.t_valid)
        waiting = self._waiting.setdefault(pid, [])
        waiting.append((s, z_body, gauss))
        for st, zb, _ in waiting:
            est = ctx.estimate(st)
            if est is not None:  # landmark = this observation moved to the navigation frame
                key = self._landmarks[pid] = ctx.new_key(3, persistent=True)  # OrientedPlane3: 3 dof
                ctx.insert_value(key, zb.transform(est[0].inverse()))
                del self._waiting[pid]
                return [self._factor(a, b, g, key) for a, b, g in waiting]
        return []

    def _forget_old(self, t: float) -> None:
        """Drop held-back observations of planes not seen again for max_delay_s
        (a plane seen once carries no information; this bounds the memory)."""
        horizon = t - self.rig.estimator.max_delay_s
        for pid in [p for p, w in self._waiting.items() if w[-1][0].t < horizon]:
            del self._waiting[pid]

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        block = float(sim.truth.get("block_m", 180.0))
        half_w = float(sim.truth.get("street_half_width_m", 10.0))
        max_r = float(sim.truth.get("max_range_m", 40.0))
        T_bs = cfg.extrinsic.pose3()
        ts, vals = [], []
        for ti in sample_times(truth, cfg, sim):
            R, p, _ = truth.at(ti)
            T_ns = gtsam.Pose3(gtsam.Rot3(R), p).compose(T_bs)
            for pid, nrm, d in _facades_near(T_ns.translation(), block, half_w, max_r):
                z = gtsam.OrientedPlane3(gtsam.Unit3(nrm), d).transform(T_ns)
                nz = (gtsam.Rot3.Expmap(rng.normal(0, math.radians(n.sigma_normal_deg), 3)).matrix()
                      @ z.normal().point3())
                ts.append(ti)
                vals.append([pid, *nz, z.distance() + rng.normal(0, n.sigma_d_m)])
        return emit(cfg, sim, rng, np.asarray(ts), np.asarray(vals).reshape(-1, 5))
