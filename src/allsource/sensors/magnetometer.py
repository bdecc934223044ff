"""3-axis magnetometer, map matching: the front end compares the measured
field with a pre-built map and reports up to 20 candidate positions (signal
peaks), at most one of them true (paper III-B.6).
    value = [e_1, n_1, u_1, e_2, n_2, u_2, ...]   (K <= max_peaks candidates, m, navigation frame)
of the sensor position (body origin + extrinsic translation). Each reading is
a Gaussian mixture over the candidates plus a "none is true" hypothesis,
solved by EM (noise/mixture.py): at every periodic update the E-step weighs
the peaks at the current estimate, and the M-step is the one Gaussian those
weights make, held in the graph as a built-in GPSFactorArm (replaced when the
weights change). A reading attached to a nearby state is bridged by that
state's current velocity estimate (0.1 s x 0.05 m/s of velocity error is
millimetres against the peaks' metres). A reading's covariance (3K x 3K),
when given, supplies the per-peak covariance from its first 3x3 block.

Simulated: n_peaks (sim.truth, 20) candidates per reading, the true one (with
probability p_true, default 1) at the true sensor position plus the peak
noise, the others uniform within +-spread_m (200) horizontally and
+-spread_v_m (5) vertically around it, in random order."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from pydantic import Field

from ..noise.mixture import UpdateMixture, refresh_all
from ..noise.robust import apply_robust
from ..api import NoiseParams, SensorInfo, SensorPlugin
from ..sim_api import emit, sample_times, sensor_pose


class MagnetometerNoise(NoiseParams):
    sigma_h: float = Field(3.0, gt=0, description="horizontal sigma of a peak, m")
    sigma_v: float | None = Field(None, gt=0, description="vertical sigma of a peak, m (default: sigma_h)")
    null_weight: float = Field(0.05, ge=0, lt=1, description="prior probability that no peak is true")
    null_sigma_m: float = Field(100.0, gt=0, description="spread of the no-peak hypothesis, m")
    max_peaks: int = Field(20, ge=1, description="most peaks of a reading's likelihood kept")
    mixture_kind: Literal["sum", "max"] = Field("sum", description=(
        "sum: EM responsibilities over the peaks (the paper's); max: the most likely peak only"))


@dataclass(eq=False)
class _Fix:
    state: object
    dt: float                  # reading time - state time (nearest-state attachment)
    t: float
    mix: UpdateMixture
    handle: object = None      # the Gaussian factor the graph holds for it now


class MagnetometerSensor(SensorPlugin):
    noise_mixture = False
    noise_mixture_note = "its map matching is a mixture over the map's peaks already (noise.mixture_kind)"
    type_name = "magnetometer"
    info = SensorInfo("unary", "global", ("position",), 3)
    Noise = MagnetometerNoise
    gaussian = False   # a mixture over the map's peaks: it bounds its own influence
    value_size = None
    template_rate_hz = 10.0
    # 10 Hz fixes would triple the states of a camera rig; the nearest state, bridged by its
    # velocity, gives the same answer (paper III-C makes a state per reading: attach: own_state)
    attach_modes = ("nearest", "own_state")

    def check(self, m):
        n = m.value.size
        if n == 0 or n % 3:
            return f"value of {n} numbers is not a list of 3D peaks"
        if n // 3 > self.noise.max_peaks:
            return f"{n // 3} peaks (more than max_peaks={self.noise.max_peaks})"
        return None

    def __init__(self, config, rig):
        super().__init__(config, rig)
        self._fixes: list[_Fix] = []
        self._arm = np.asarray(config.extrinsic.translation, float)

    def factors(self, m, ctx):
        """Only recorded: its factor is made at the update (before_update)."""
        n = self.noise
        c = m.covariance_matrix()
        cov = c[:3, :3] if c is not None else np.diag(np.square([n.sigma_h, n.sigma_h, n.sigma_v or n.sigma_h]))
        K = m.value.size // 3
        mix = UpdateMixture(m.value.reshape(K, 3), cov, null_weight=n.null_weight, null_sigma=n.null_sigma_m,
                            kind=n.mixture_kind)
        self._fixes.append(_Fix(ctx.state(m.t_valid), ctx.offset(m.t_valid), m.t_valid, mix))
        return []

    def before_update(self, ctx, horizon: float) -> None:
        """E-step of every reading in the window at the current estimate; a
        reading whose weights changed gets its new Gaussian."""
        ready, pos, vels = [], [], []
        for f in self._fixes:   # purge() keeps only those whose state is in the window
            est = ctx.estimate(f.state)
            if est is not None:
                vel = np.asarray(est[1], float)
                ready.append(f)
                pos.append(est[0].transformFrom(self._arm) + f.dt * vel)
                vels.append(vel)
        if not ready:
            return
        for f, vel, changed in zip(ready, vels, refresh_all([f.mix for f in ready], np.array(pos))):
            if not changed:
                continue
            ctx.remove_factor(f.handle)
            f.handle = None
            if f.mix.center is not None:
                f.handle = ctx.add_factor(gtsam.GPSFactorArm(
                    f.state.pose, f.mix.center - f.dt * vel, self._arm,
                    apply_robust(gtsam.noiseModel.Gaussian.Covariance(f.mix.cov / f.mix.W), self.config.robust)),
                    t=f.t)

    def purge(self, t: float) -> None:
        self._fixes = [f for f in self._fixes if f.state.t >= t]

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        k = int(sim.truth.get("n_peaks", 20))
        spread = float(sim.truth.get("spread_m", 200.0))
        spread_v = float(sim.truth.get("spread_v_m", 5.0))
        p_true = float(sim.truth.get("p_true", 1.0))
        sig = np.array([n.sigma_h, n.sigma_h, n.sigma_v or n.sigma_h])
        ts, vals = [], []
        for ti in sample_times(truth, cfg, sim):
            ps = sensor_pose(truth, cfg, ti)[4]
            peaks = ps + rng.uniform(-1, 1, (k, 3)) * np.array([spread, spread, spread_v])
            if rng.random() < p_true:
                peaks[0] = ps + rng.normal(0, 1, 3) * sig
            ts.append(ti)
            vals.append(peaks[rng.permutation(k)].reshape(-1))
        return emit(cfg, sim, rng, np.asarray(ts), np.asarray(vals).reshape(len(ts), 3 * k))
