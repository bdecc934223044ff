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
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from pydantic import Field

from ..factors.whitened import with_robust
from ..api import NoiseParams, SensorInfo, SensorPlugin


class PlanesNoise(NoiseParams):
    sigma_normal_deg: float = Field(0.5, gt=0, description="normal direction noise, deg")
    sigma_d_m: float = Field(0.05, gt=0, description="plane distance noise, m")


class PlanesSensor(SensorPlugin):
    type_name = "planes"
    info = SensorInfo("binary", "differential", ("rotation", "position"), 6)  # paper Fig. 2
    Noise = PlanesNoise
    value_size = 5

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
