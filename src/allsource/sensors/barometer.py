"""Barometer. Value: [pressure_pa]. GTSAM's BarometricFactor with the
barometer's own bias block (metres of height), carried only on states with
barometer readings and linked by a random walk (paper III-B). By default a
reading makes no state of its own (`attach: grid`): it goes to the nearest
state of the estimator's grid, its height carried over the offset dt (at most
state_interval_s / 2) by that state's vertical velocity estimate, h - v_z dt.
What the bridge leaves out: the velocity's error and the vertical
acceleration, sigma_vz |dt| + a_z dt^2 / 2, 2.5 cm at 0.05 m/s and 1 cm at
0.1 m/s^2 over 0.5 s, against the barometer's 0.5 m. From a bag: a
FluidPressure. Simulated: the standard atmosphere at the true height, plus a
random-walk bias (its start from sim.truth bias_m) and white noise."""

from __future__ import annotations

import gtsam
import numpy as np
from pydantic import Field

from ..api import BiasBlock, NoiseParams, Reject, RosMapping, SensorInfo, SensorPlugin
from ..sim_api import emit, sample_times
from . import ros_msgs


class BaroNoise(NoiseParams):
    sigma_m: float = Field(0.5, gt=0, description="height noise, m")
    bias_prior_m: float = Field(5.0, gt=0, description="sigma of the initial height bias, m")
    bias_rw: float = Field(0.01, gt=0, description="bias random walk, m/sqrt(s)")


def _from_ros(msgtype, msg, t, ctx):
    return [msg.fluid_pressure], None


class BarometerSensor(SensorPlugin):
    type_name = "barometer"
    info = SensorInfo("unary", "global", ("altitude",), 1)
    Noise = BaroNoise
    value_size = 1
    template_rate_hz = 5.0
    ros = RosMapping((ros_msgs.FLUID_PRESSURE,), _from_ros, suggested=(ros_msgs.FLUID_PRESSURE,))
    # 5 Hz readings on 1 Hz states: a state each made the window 4.7x as large (56 states
    # against 12) for a height a vertical velocity carries over half a second
    attach_modes = ("grid", "own_state")

    def __init__(self, config, rig):
        super().__init__(config, rig)
        # BarometricFactor compares pose z with the height above sea level;
        # our navigation frame's z is height above the origin
        self._alt0 = rig.origin.alt_m if rig.origin is not None else 0.0
        self._conv = gtsam.BarometricFactor(0, 1, 101.325, gtsam.noiseModel.Unit.Create(1))

    def check(self, m):
        if not 1e3 < m.value[0] < 2e5:
            return f"pressure {m.value[0]:.1f} Pa out of range"
        return None

    def bias_block(self):
        n = self.noise
        return BiasBlock(
            initial=0.0,
            prior=lambda k: gtsam.PriorFactorDouble(k, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, n.bias_prior_m)),
            between=lambda a, b, dt: gtsam.BetweenFactorDouble(
                a, b, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, n.bias_rw * np.sqrt(max(dt, 1e-6)))))

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        h = self._conv.heightOut(m.value[0] / 1000.0) - self._alt0
        dt = ctx.offset(m.t_valid)
        if dt:
            est = ctx.estimate(s)
            if est is None:
                raise Reject("no estimate to bridge", f"state at {s.t:.3f} s has no estimate yet")
            h -= float(est[1][2]) * dt
        kb = ctx.bias_key(self.id, s)
        return [gtsam.BarometricFactor(s.pose, kb, self._conv.baroOut(h), self.noise_model([self.noise.sigma_m], m))]

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        t = sample_times(truth, cfg, sim)
        alt0 = rig.origin.alt_m if rig.origin is not None else 0.0
        b0 = float(sim.truth.get("bias_m", rng.normal(0, 2.0)))
        dts = np.diff(t, prepend=t[0] if len(t) else 0.0)
        bias = b0 + np.cumsum(rng.normal(0, 1, len(t)) * n.bias_rw * np.sqrt(dts))
        vals = [[height_to_pressure_pa(alt0 + truth.at(ti)[1][2] + b + rng.normal(0, n.sigma_m))]
                for ti, b in zip(t, bias)]
        return emit(cfg, sim, rng, t, vals)


def height_to_pressure_pa(h_asl: float) -> float:
    """The standard atmosphere GTSAM's BarometricFactor inverts (for simulators)."""
    return 1000.0 * gtsam.BarometricFactor(0, 1, 101.325, gtsam.noiseModel.Unit.Create(1)).baroOut(h_asl)
