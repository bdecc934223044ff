"""The estimator with the installed sensor types: the composition root that
passes the default sensor registry into the core (core/estimator.py), which
never names a sensor type itself."""

from __future__ import annotations

from .core.estimator import Estimator as _CoreEstimator
from .core.estimator import Prediction, Solution
from .rig import Rig
from .sensors.registry import SensorRegistry, default_registry

__all__ = ["Estimator", "Prediction", "Solution"]


class Estimator(_CoreEstimator):
    def __init__(self, rig: Rig, registry: SensorRegistry | None = None, record: bool = False,
                 smoother: str | None = None):
        super().__init__(rig, registry or default_registry(), record=record, smoother=smoother)
