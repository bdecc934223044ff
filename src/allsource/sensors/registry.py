"""Sensor-type registry: built-ins plus third-party plugins found through the
`allsource.sensors` entry point (each entry names a SensorPlugin subclass)."""

from __future__ import annotations

import importlib
import logging
from importlib.metadata import entry_points

from ..api import SensorPlugin

log = logging.getLogger(__name__)

# type name -> "module:Class"; imported lazily so the registry stays cheap
_BUILTINS = {
    "imu": "allsource.sensors.imu:ImuSensor",
    "gps": "allsource.sensors.gps:GpsSensor",
    "barometer": "allsource.sensors.barometer:BarometerSensor",
    "compass": "allsource.sensors.compass:CompassSensor",
    "odometer": "allsource.sensors.odometer:OdometerSensor",
    "planar_odometer": "allsource.sensors.planar_odometer:PlanarOdometerSensor",
    "pseudorange": "allsource.sensors.pseudorange:PseudorangeSensor",
    "delta_range": "allsource.sensors.pseudorange:DeltaRangeSensor",
    "tdoa": "allsource.sensors.tdoa:TdoaSensor",
    "lidar2d": "allsource.sensors.lidar2d:Lidar2dSensor",
    "planes": "allsource.sensors.planes:PlanesSensor",
    "magnetometer": "allsource.sensors.magnetometer:MagnetometerSensor",
    "ranging": "allsource.sensors.ranging:RangingSensor",
    "inclinometer": "allsource.sensors.inclinometer:InclinometerSensor",
    "camera": "allsource.sensors.camera:CameraSensor",
    "stereo_camera": "allsource.sensors.camera:StereoCameraSensor",
}

ENTRY_POINT_GROUP = "allsource.sensors"


def _load(target: str) -> type[SensorPlugin]:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


class SensorRegistry:
    def __init__(self, discover: bool = True):
        self._targets: dict[str, str] = dict(_BUILTINS)
        self._classes: dict[str, type[SensorPlugin]] = {}
        if discover:
            for ep in entry_points(group=ENTRY_POINT_GROUP):
                if ep.name in self._targets:
                    log.warning("sensor plugin %r from %s shadows an existing type", ep.name, ep.value)
                self._targets[ep.name] = ep.value

    def register(self, cls: type[SensorPlugin]) -> type[SensorPlugin]:
        """Register a plugin class at run time (usable as a decorator)."""
        if not (isinstance(cls, type) and issubclass(cls, SensorPlugin)):
            raise TypeError(f"{cls!r} is not a SensorPlugin subclass")
        self._classes[cls.type_name] = cls
        self._targets.setdefault(cls.type_name, f"{cls.__module__}:{cls.__name__}")
        return cls

    def names(self) -> list[str]:
        return sorted(self._targets)

    def get(self, type_name: str) -> type[SensorPlugin]:
        if type_name not in self._classes:
            target = self._targets[type_name]  # KeyError for unknown types
            cls = _load(target)
            if not issubclass(cls, SensorPlugin):
                raise TypeError(f"entry point {type_name!r} -> {target} is not a SensorPlugin")
            self._classes[type_name] = cls
        return self._classes[type_name]


_DEFAULT: SensorRegistry | None = None


def default_registry() -> SensorRegistry:
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = SensorRegistry()
    return _DEFAULT
