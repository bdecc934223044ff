"""Simulated sensors: each turns the ground truth into the same Measurements a
real front end would produce (rates, white noise, biases, latencies,
dropout windows). One model per sensor type, registered by type name."""

from __future__ import annotations

from typing import Callable, Literal

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..measurement import Measurement
from ..rig import Rig, SensorConfig
from ..sensors.barometer import height_to_pressure_pa
from ..sensors.registry import default_registry
from .trajectory import Truth


class SimSettings(BaseModel):
    """How the simulator corrupts a sensor, beyond the rig's noise figures."""
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    dropouts: list[tuple[float, float]] = Field(default_factory=list, description="[start, end) s, no output")
    latency: Literal["fixed", "uniform"] = "fixed"  # uniform: U(0, latency_s) per reading
    phase_s: float = 0.0
    truth: dict = Field(default_factory=dict, description="type-specific true error parameters")


Model = Callable[[Truth, SensorConfig, SimSettings, Rig, np.random.Generator], list[Measurement]]
_MODELS: dict[str, Model] = {}


def sensor_model(type_name: str):
    def deco(fn: Model) -> Model:
        _MODELS[type_name] = fn
        return fn
    return deco


def simulate_sensor(truth: Truth, cfg: SensorConfig, sim: SimSettings, rig: Rig,
                    rng: np.random.Generator) -> list[Measurement]:
    try:
        model = _MODELS[cfg.type]
    except KeyError:
        raise ValueError(f"no simulator model for sensor type {cfg.type!r} "
                         f"(have: {', '.join(sorted(_MODELS))})") from None
    return model(truth, cfg, sim, rig, rng)


def sample_times(truth: Truth, cfg: SensorConfig, sim: SimSettings) -> np.ndarray:
    """Reading times at the sensor's rate, minus the dropout windows."""
    t0, t1 = truth.t[0], truth.t[-1]
    n = int(np.floor((t1 - t0 - sim.phase_s) * cfg.rate_hz + 1e-9)) + 1
    t = t0 + sim.phase_s + np.arange(n) / cfg.rate_hz
    t = t[t <= t1 + 1e-12]
    keep = np.ones(len(t), bool)
    for a, b in sim.dropouts:
        keep &= ~((t >= a) & (t < b))
    return t[keep]


def _arrivals(t: np.ndarray, cfg: SensorConfig, sim: SimSettings, rng) -> np.ndarray:
    if sim.latency == "uniform":
        return t + rng.uniform(0.0, cfg.latency_s, len(t))
    return t + cfg.latency_s


def _noise(cfg: SensorConfig):
    return default_registry().get(cfg.type).validate_noise(cfg.noise)


def _emit(cfg, sim, rng, t, values) -> list[Measurement]:
    ta = _arrivals(t, cfg, sim, rng)
    return [Measurement(cfg.id, float(a), float(b), np.asarray(v, float)) for a, b, v in zip(t, ta, values)]


@sensor_model("imu")
def _imu(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    rate = cfg.rate_hz
    if abs(rate - 1.0 / np.median(np.diff(truth.t))) > 1e-6:
        raise ValueError(f"IMU {cfg.id!r}: rate {rate} Hz must equal the truth rate")
    N = len(truth.t)
    dt = 1.0 / rate
    ini = rig.initial
    ba0 = np.asarray(sim.truth.get("accel_bias", rng.normal(0, ini.accel_bias_sigma, 3)), float)
    bg0 = np.asarray(sim.truth.get("gyro_bias", rng.normal(0, ini.gyro_bias_sigma, 3)), float)
    ba = ba0 + np.cumsum(rng.normal(0, n.accel_bias_rw * np.sqrt(dt), (N, 3)), axis=0)
    bg = bg0 + np.cumsum(rng.normal(0, n.gyro_bias_rw * np.sqrt(dt), (N, 3)), axis=0)
    acc = truth.specific_force + ba + rng.normal(0, n.accel_noise_density * np.sqrt(rate), (N, 3))
    gyr = truth.gyro + bg + rng.normal(0, n.gyro_noise_density * np.sqrt(rate), (N, 3))
    keep = np.ones(N, bool)
    for a, b in sim.dropouts:
        keep &= ~((truth.t >= a) & (truth.t < b))
    t = truth.t[keep]
    return _emit(cfg, sim, rng, t, np.hstack([acc, gyr])[keep])


@sensor_model("gps")
def _gps(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    t = sample_times(truth, cfg, sim)
    arm = np.asarray(cfg.extrinsic.translation, float)
    sig = np.array([n.sigma_h, n.sigma_h, n.sigma_v or n.sigma_h])
    vals = []
    for ti in t:
        R, p, _ = truth.at(ti)
        vals.append(p + R @ arm + rng.normal(0, 1, 3) * sig)
    return _emit(cfg, sim, rng, t, vals)


@sensor_model("barometer")
def _barometer(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    t = sample_times(truth, cfg, sim)
    alt0 = rig.origin.alt_m if rig.origin is not None else 0.0
    b0 = float(sim.truth.get("bias_m", rng.normal(0, 2.0)))
    dts = np.diff(t, prepend=t[0] if len(t) else 0.0)
    bias = b0 + np.cumsum(rng.normal(0, 1, len(t)) * n.bias_rw * np.sqrt(dts))
    vals = [[height_to_pressure_pa(alt0 + truth.at(ti)[1][2] + b + rng.normal(0, n.sigma_m))]
            for ti, b in zip(t, bias)]
    return _emit(cfg, sim, rng, t, vals)


@sensor_model("compass")
def _compass(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    t = sample_times(truth, cfg, sim)
    R_bs = cfg.extrinsic.pose3().rotation().matrix()
    vals = []
    for ti in t:
        c = truth.at(ti)[0] @ R_bs[:, 0]
        y = np.arctan2(c[1], c[0]) + rng.normal(0, np.radians(n.sigma_deg))
        vals.append([(y + np.pi) % (2 * np.pi) - np.pi])
    return _emit(cfg, sim, rng, t, vals)


@sensor_model("odometer")
def _odometer(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    t = sample_times(truth, cfg, sim)
    R_bs = cfg.extrinsic.pose3().rotation().matrix()
    scale = 1.0 + float(sim.truth.get("scale_error", 0.0))
    vals = []
    for ti in t:
        R, _, v = truth.at(ti)
        vals.append([scale * (R_bs[:, 0] @ (R.T @ v)) + rng.normal(0, n.sigma_mps)])
    return _emit(cfg, sim, rng, t, vals)


@sensor_model("planar_odometer")
def _planar_odometer(truth, cfg, sim, rig, rng):
    """The mean twist over each interval, as wheel odometry reports it: the log of
    the ground-plane relative pose from the previous reading, over dt."""
    import gtsam
    n = _noise(cfg)
    t = sample_times(truth, cfg, sim)
    vals, prev = [], None

    def pose2(ti):
        R, p, _ = truth.at(ti)
        return gtsam.Pose2(p[0], p[1], math.atan2(R[1, 0], R[0, 0]))
    for ti in t:
        tp = prev if prev is not None else ti - 1.0 / cfg.rate_hz
        dt = ti - tp
        xi = gtsam.Pose2.Logmap(pose2(tp).between(pose2(ti))) / dt
        vals.append([xi[0] + rng.normal(0, n.sigma_v_mps), xi[1] + rng.normal(0, n.sigma_v_mps),
                     xi[2] + rng.normal(0, n.sigma_wz_radps)])
        prev = ti
    return _emit(cfg, sim, rng, t, vals)


def _load_more_models() -> None:
    """Models of further sensor types live in their own modules; importing them registers them."""
    import importlib
    for mod in ("allsource.sim.aiding_models", "allsource.sim.camera_models"):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:
                raise


_load_more_models()
