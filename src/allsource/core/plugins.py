"""The sensor lifecycle: every sensor known to the estimator, active or not.

Each sensor's plugin is built from the registry the estimator was given (the
core never names a sensor type); sensors are plugged in, unplugged and
switched on and off while the estimator runs. The motion model is the motion
source's (a plugin that gives one), else constant velocity.
"""

from __future__ import annotations

import math
from typing import Protocol

from ..api import SensorPlugin
from ..rig import Rig, SensorConfig
from ..motion.constant_velocity import ConstantVelocityModel
from .noise_mixtures import NoiseMixtures


class Registry(Protocol):
    """Where the sensor types come from (registry.SensorRegistry is one)."""

    def get(self, type_name: str) -> type[SensorPlugin]:
        """The plugin class of a type; KeyError when there is none."""


class Plugins:
    def __init__(self, rig: Rig, registry: Registry, cfg, smoother: str):
        self.rig = rig
        self.registry = registry
        self.cfg = cfg
        self.smoother = smoother
        self.plugins: dict[str, SensorPlugin] = {}   # every sensor known, active or not
        self.active: set[str] = set()
        self.nearest: set[str] = set()               # sensors whose readings use the nearest state
        self.grid: set[str] = set()                  # sensors whose readings use the nearest grid state
        self.composed: set[str] = set()              # sensors whose readings make no state (composed)
        self.motion_id: str | None = None
        self.motion = None
        self.noise_mixtures = NoiseMixtures()        # the rig's `mixture` of each sensor that has one
        for sc in rig.sensors:
            self._make(sc)
        if self.motion is None:
            self.motion = ConstantVelocityModel(cfg.cv_accel_sigma, math.radians(cfg.cv_rot_sigma_deg),
                                                up_accel_density=cfg.cv_up_accel_sigma)
        self._check_lag()

    def _check_lag(self) -> None:
        if self.smoother == "full":
            return
        need = (max((s.latency_s for s in self.rig.sensors), default=0.0) + self.cfg.state_interval_s
                + 1.0 / self.cfg.output_rate_hz)
        if self.cfg.lag_s < need:
            raise ValueError(f"estimator.lag_s = {self.cfg.lag_s:g} s is too short for this rig: a reading "
                             f"may arrive up to its latency late and must still find its states in the window; "
                             f"use at least max latency + state_interval_s + one output period = {need:g} s")

    def _make(self, sc: SensorConfig, running: bool = False) -> SensorPlugin:
        """Build and register a sensor's plugin; every check comes before any change."""
        cls = self.registry.get(sc.type)
        mode = sc.attach or cls.attach_modes[0]
        if mode not in cls.attach_modes:
            raise ValueError(f"sensor {sc.id!r}: a {sc.type} cannot attach to the {mode!r} state "
                             f"(it can: {', '.join(cls.attach_modes)})")
        if sc.has_mixture and mode == "composed":
            raise ValueError(f"sensor {sc.id!r}: attach: composed takes no `mixture` (its factor composes "
                             "many readings; use `robust`, applied to the composition, or attach: own_state)")
        if sc.has_mixture and not cls.noise_mixture:
            raise ValueError(f"sensor {sc.id!r}: a {sc.type} takes no `mixture` ({cls.noise_mixture_note})")
        plugin = cls(sc, self.rig)
        mm = plugin.motion_model()
        if mm is not None:
            if self.motion_id is not None:
                raise ValueError(f"sensor {sc.id!r}: only one motion source is supported; "
                                 f"{self.motion_id!r} already provides one")
            if running:  # the states made so far lack its model's variables
                raise ValueError(f"a motion source ({sc.type}) cannot be plugged in after start: declare it "
                                 "in the rig with enabled: false and add it later")
            self.motion, self.motion_id = mm, sc.id
        self.plugins[sc.id] = plugin
        self.noise_mixtures.add(sc.id, sc.mixture)
        if mode == "nearest":
            self.nearest.add(sc.id)
        elif mode == "grid" and self.smoother != "full":
            # the bridge reads the state's estimate: the fixed lag's commits stop at the data
            # horizon, so it does not depend on the arrival order; the full history's estimate
            # does, so there a grid reading keeps a state of its own
            self.grid.add(sc.id)
        elif mode == "composed":
            self.composed.add(sc.id)
        if sc.enabled:
            self.active.add(sc.id)
        return plugin

    def add(self, config: SensorConfig) -> None:
        """Plug a sensor in while running (or re-activate a known one, with the
        configuration it was declared with)."""
        known = self.plugins.get(config.id)
        if known is not None:
            if config.model_copy(update={"enabled": True}) != known.config.model_copy(update={"enabled": True}):
                raise ValueError(f"sensor {config.id!r} is known with another configuration; to change "
                                 "it, add it under a new id (its plugin holds state built with the old one)")
            self.active.add(config.id)
            return
        try:
            self.registry.get(config.type)
        except KeyError:
            raise ValueError(f"unknown sensor type {config.type!r}") from None
        if self.smoother != "full" and config.latency_s + self.cfg.state_interval_s > self.cfg.lag_s:
            raise ValueError(f"sensor {config.id!r}: latency {config.latency_s:g} s does not fit the "
                             f"fixed-lag window (estimator.lag_s = {self.cfg.lag_s:g} s)")
        self._make(config.model_copy(update={"enabled": True}), running=True)

    def remove(self, sensor_id: str) -> None:
        """Unplug a sensor; its past factors stay, new readings are rejected."""
        if sensor_id not in self.plugins:
            raise KeyError(f"unknown sensor {sensor_id!r}")
        self.active.discard(sensor_id)

    def set_active(self, ids) -> None:
        ids = set(ids)
        unknown = ids - set(self.plugins)
        if unknown:
            raise KeyError(f"unknown sensors {sorted(unknown)}")
        self.active = ids

    @property
    def max_latency(self) -> float:
        return max((self.plugins[s].config.latency_s for s in self.active), default=0.0)
