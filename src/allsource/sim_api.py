"""The types a sensor type's simulator model sees (`SensorPlugin.simulate`).

A model turns the ground truth into the Measurements a real front end would
produce: its rate (`sample_times`), white noise and biases from the rig's
noise figures, latencies (`emit`), dropout windows and outliers. It lives in
the sensor type's own module; `allsource.sim` calls it through the sensor
registry and imports no sensor module.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .measurement import Measurement

if TYPE_CHECKING:  # pragma: no cover
    from .rig import SensorConfig
    from .sim.trajectory import Truth


class SimSettings(BaseModel):
    """How the simulator corrupts a sensor, beyond the rig's noise figures."""
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    dropouts: list[tuple[float, float]] = Field(default_factory=list, description="[start, end) s, no output")
    latency: Literal["fixed", "uniform"] = "fixed"  # uniform: U(0, latency_s) per reading
    phase_s: float = 0.0
    truth: dict = Field(default_factory=dict, description="type-specific true error parameters")


def sample_times(truth: "Truth", cfg: "SensorConfig", sim: SimSettings) -> np.ndarray:
    """Reading times at the sensor's rate, minus the dropout windows."""
    t0, t1 = truth.t[0], truth.t[-1]
    n = int(np.floor((t1 - t0 - sim.phase_s) * cfg.rate_hz + 1e-9)) + 1
    t = t0 + sim.phase_s + np.arange(n) / cfg.rate_hz
    t = t[t <= t1 + 1e-12]
    keep = np.ones(len(t), bool)
    for a, b in sim.dropouts:
        keep &= ~((t >= a) & (t < b))
    return t[keep]


def arrivals(t: np.ndarray, cfg: "SensorConfig", sim: SimSettings, rng: np.random.Generator) -> np.ndarray:
    """Arrival times of readings valid at t: the sensor's latency, fixed or U(0, latency_s)."""
    if sim.latency == "uniform":
        return t + rng.uniform(0.0, cfg.latency_s, len(t))
    return t + cfg.latency_s


def emit(cfg: "SensorConfig", sim: SimSettings, rng: np.random.Generator, t, values) -> list[Measurement]:
    """The readings valid at t with these values, with their arrival times."""
    ta = arrivals(t, cfg, sim, rng)
    return [Measurement(cfg.id, float(a), float(b), np.asarray(v, float)) for a, b, v in zip(t, ta, values)]


def pick(n: int, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Exactly round(rate * n) of n readings, at random (a mask)."""
    hit = np.zeros(n, bool)
    k = int(round(rate * n))
    if k:
        hit[rng.choice(n, size=min(k, n), replace=False)] = True
    return hit


def scalar_outliers(n: int, sim: SimSettings, rng: np.random.Generator, positive: bool = True) -> np.ndarray:
    """Offsets for n scalar readings: sim.truth's outlier_rate of them (exactly) get
    outlier_m [lo, hi] (default 50..500), positive (a NLOS delay) or of random sign."""
    rate = float(sim.truth.get("outlier_rate", 0.0))
    out = np.zeros(n)
    if rate <= 0 or n == 0:
        return out
    lo, hi = sim.truth.get("outlier_m", (50.0, 500.0))
    hit = pick(n, rate, rng)
    mag = rng.uniform(lo, hi, n)
    sign = np.ones(n) if positive else rng.choice([-1.0, 1.0], n)
    out[hit] = (mag * sign)[hit]
    return out


def sensor_pose(truth: "Truth", cfg: "SensorConfig", t: float):
    """(R, p, v) of the body and (R, p) of the sensor frame (the rig's extrinsic) at t."""
    R, p, v = truth.at(t)
    T_bs = cfg.extrinsic.pose3()
    return R, p, v, R @ T_bs.rotation().matrix(), p + R @ np.asarray(T_bs.translation())


def body_rate(truth: "Truth", t: float) -> np.ndarray:
    """The true body angular rate at t (the sample at or before it)."""
    k = int(np.clip(np.searchsorted(truth.t, t, side="right") - 1, 0, len(truth.t) - 1))
    return truth.gyro[k]


def beacons(sim: SimSettings) -> np.ndarray:
    """Beacon positions (N, 3) from sim.truth.beacons; default four at the corners
    of a 1 km square around the origin, 20 m up."""
    b = sim.truth.get("beacons")
    if b is None:
        b = [[-500.0, -500.0, 20.0], [500.0, -500.0, 20.0], [500.0, 500.0, 20.0], [-500.0, 500.0, 20.0]]
    return np.asarray(b, float).reshape(-1, 3)
