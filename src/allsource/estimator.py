"""The estimator with the installed sensor types: the composition root that
passes the default sensor registry into the core (core/estimator.py), which
never names a sensor type itself."""

from __future__ import annotations

from .core.estimator import Estimator as _CoreEstimator
from .core.estimator import Prediction, Solution
from .rig import Rig, check_types
from .registry import SensorRegistry, default_registry

__all__ = ["Estimator", "Prediction", "Solution"]


class Estimator(_CoreEstimator):
    def __init__(self, rig: Rig, registry: SensorRegistry | None = None, record: bool = False,
                 smoother: str | None = None):
        registry = registry or default_registry()
        check_types(rig, registry)   # a rig parsed without a registry: its types are checked here
        super().__init__(rig, registry, record=record, smoother=smoother)
